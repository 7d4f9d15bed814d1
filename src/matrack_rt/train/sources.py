"""Where training triplets come from: synthetic night scenes, still images (one image, jittered
views, as trackers use COCO), and tracking datasets (GOT-10k, LaSOT, TrackingNet, COCO folders).

A source's ``sample(rng)`` returns three ``(frame, box, visible)`` views: the static template, the
dynamic template and the search frame, boxes in frame pixels (x, y, w, h).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ..errors import DatasetError
from ..eval.datasets import Sequence, load_dataset
from ..lowlight import apply_low_light, sample_low_light
from ..synth import TRAIN_SEEDS, Scene, SceneConfig, background_canvas

View = tuple[np.ndarray, np.ndarray, bool]


class Source(Protocol):
    def sample(self, rng: np.random.Generator) -> list[View]: ...


class SyntheticSource:
    """Three frames of one synthetic night scene (train seeds only), gaps of up to ``max_gap``."""

    def __init__(self, width: int = 320, height: int = 240, max_gap: int = 30) -> None:
        self.cfg = SceneConfig(width=width, height=height, min_target=6, max_target=56)
        self.max_gap = max_gap

    def sample(self, rng: np.random.Generator) -> list[View]:
        seed = int(rng.integers(TRAIN_SEEDS.start, TRAIN_SEEDS.stop))
        scene = Scene(seed, self.cfg, "train")
        views: list[View] = []
        for k in range(3):
            for _ in range(40):  # advance until the target is (mostly) visible for templates
                if k:
                    for _ in range(int(rng.integers(1, self.max_gap // 2 + 1))):
                        scene.step()
                frame, box, vis = scene.render()
                need = 0.9 if k < 2 else 0.0
                if vis >= need and (k < 2 or vis > 0.3 or rng.random() < 0.1):
                    break
                if k == 0:
                    scene.target.pos = scene.cam.copy()
                    scene.occluders = []
            views.append((frame, box, bool(vis > 0.3 and np.isfinite(box).all())))
        return views


class StillImageSource:
    """One image (natural or procedural), a random region as the target, three views of it."""

    def __init__(self, night_probability: float = 0.8) -> None:
        self.night_probability = night_probability

    def sample(self, rng: np.random.Generator) -> list[View]:
        h, w = 240, 320
        img = background_canvas(rng, h, w, "mixed")
        side = float(np.exp(rng.uniform(np.log(10), np.log(80))))
        aspect = float(np.exp(rng.uniform(-0.7, 0.7)))
        bw, bh = side * np.sqrt(aspect), side / np.sqrt(aspect)
        box = np.array([rng.uniform(0, w - bw), rng.uniform(0, h - bh), bw, bh])
        night = sample_low_light(rng) if rng.random() < self.night_probability else None
        views = []
        for _ in range(3):
            frame = apply_low_light(img, night, rng) if night else img.copy()
            views.append((frame, box.copy(), True))
        return views


class SequenceSource:
    """Triplets from real sequences (GOT-10k, LaSOT, TrackingNet, or any reader of eval.datasets).

    Frames are at most ``max_gap`` apart (OSTrack uses 200); day footage is darkened by the
    low-light model with probability ``night_probability`` (the paper adds night datasets instead).
    """

    def __init__(self, sequences: list[Sequence], max_gap: int = 200, night_probability: float = 0.5) -> None:
        usable = [s for s in sequences if len(s.frames) >= 2]
        if not usable:
            raise DatasetError("SequenceSource needs at least one sequence with 2 or more frames")
        self.sequences = usable
        self.max_gap = max_gap
        self.night_probability = night_probability

    def sample(self, rng: np.random.Generator) -> list[View]:
        for _ in range(50):
            seq = self.sequences[int(rng.integers(len(self.sequences)))]
            valid = np.flatnonzero(seq.valid_mask())
            if valid.size < 1:
                continue
            i0 = int(rng.choice(valid))
            lo, hi = max(0, i0 - self.max_gap), min(len(seq.frames), i0 + self.max_gap + 1)
            near = valid[(valid >= lo) & (valid < hi)]
            idx = [i0, int(rng.choice(near)), int(rng.integers(lo, hi))]
            night = sample_low_light(rng) if rng.random() < self.night_probability else None
            views = []
            for i in idx:
                frame = cv2.imread(seq.frames[i], cv2.IMREAD_COLOR)
                if frame is None:
                    raise DatasetError(f"cannot read frame {seq.frames[i]}")
                if night:
                    frame = apply_low_light(frame, night, rng)
                views.append((frame, seq.ground_truth[i].astype(np.float64), bool(seq.valid_mask()[i])))
            return views
        raise DatasetError("no sequence with a valid ground-truth box found")


class CocoSource:
    """COCO-style detection folder: ``annotations/instances_*.json`` + the images; each object gives
    one still-image triplet (same image, three jittered views)."""

    def __init__(self, root: str | Path, split: str = "train2017", min_area: float = 100.0) -> None:
        root = Path(root)
        ann = root / "annotations" / f"instances_{split}.json"
        img_dir = root / split
        if not ann.is_file() or not img_dir.is_dir():
            raise DatasetError(f"COCO root {root} must hold annotations/instances_{split}.json and {split}/")
        data = json.loads(ann.read_text())
        files = {im["id"]: str(img_dir / im["file_name"]) for im in data["images"]}
        self.objects = [(files[a["image_id"]], np.array(a["bbox"], np.float64)) for a in data["annotations"]
                        if not a.get("iscrowd", 0) and a["bbox"][2] * a["bbox"][3] >= min_area]
        if not self.objects:
            raise DatasetError(f"no usable objects in {ann}")

    def sample(self, rng: np.random.Generator) -> list[View]:
        path, box = self.objects[int(rng.integers(len(self.objects)))]
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise DatasetError(f"cannot read {path}")
        night = sample_low_light(rng) if rng.random() < 0.5 else None
        return [((apply_low_light(img, night, rng) if night else img), box.copy(), True) for _ in range(3)]


def build_source(kind: str, root: str | None = None, **options) -> Source:
    if kind == "synthetic":
        return SyntheticSource(**options)
    if kind == "still":
        return StillImageSource(**options)
    if kind == "coco":
        if not root:
            raise DatasetError("source 'coco' needs a root")
        return CocoSource(root, **options)
    if kind in ("got10k", "lasot", "trackingnet", "otb", "uavdark135", "nat2021", "nat2021l", "darktrack2021", "vot"):
        if not root:
            raise DatasetError(f"source {kind!r} needs a root")
        return SequenceSource(list(load_dataset(kind, root)), **options)
    raise DatasetError(
        f"unknown source kind {kind!r}; expected synthetic, still, coco, got10k, lasot, trackingnet, "
        "otb, uavdark135, nat2021, nat2021l, darktrack2021 or vot"
    )
