"""Where training triplets come from: synthetic night scenes, still images (one image, jittered
views, as trackers use COCO), and tracking datasets (GOT-10k, LaSOT, TrackingNet, COCO folders).

A source's ``sample(rng)`` returns three ``(frame, box, visible)`` views: the static template, the
dynamic template and the search frame, boxes in frame pixels (x, y, w, h). The search view may carry a
fourth element, a decoy: a frame point (x, y) where something looks like the target, on which a
target-absent search crop is then centred (``data.make_sample``) instead of a random place; and a fifth,
the target's box a frame or a few before the search frame (the fourth is then None when there is no
decoy), on which the search crop is centred as the tracker centres it on the last box (a tracked crop).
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
from ..synth import TRAIN_SEEDS, Scene, SceneConfig, background_canvas, make_look_alike

View = tuple[np.ndarray, np.ndarray, bool]  # the search view may add a decoy point and a previous box (docstring)


def with_previous_box(view: tuple, previous: np.ndarray) -> tuple:
    """The search ``view`` with the target's earlier box as its fifth element (decoy kept, else None)."""
    decoy = view[3] if len(view) > 3 else None
    return (*view[:3], decoy, previous)


def _check_probability(name: str, value) -> float:
    """``value`` as a float if it is a number in [0, 1] (a bool is not), else DatasetError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
        raise DatasetError(f"{name} must be in [0, 1], got {value!r}")
    return float(value)


class Source(Protocol):
    def sample(self, rng: np.random.Generator) -> list[View]: ...


def place_look_alike_beside(scene: Scene, rng: np.random.Generator, near: tuple[float, float] = (1.0, 2.5)) -> None:
    """Move one look-alike (adding one if the scene has none) next to the target, ``near`` target sides
    away (centre to centre), drifting with it.

    Hard negatives for the tracker's discrimination: the synthetic night failures are gradual walks onto
    a look-alike beside the target while the score stays high. Uniformly placed
    distractors rarely fall inside the search region next to the target, so the model seldom has to tell
    the two apart.
    """
    t = scene.target
    if not scene.distractors:  # placed and set moving below
        scene.distractors.append(make_look_alike(rng, t, t.pos, np.zeros(2), scene.cfg.target_speed))
    d = scene.distractors[int(rng.integers(0, len(scene.distractors)))]
    side = float(np.sqrt(np.prod(t.base_size * t.scale)))
    angle = rng.uniform(0, 2 * np.pi)
    d.pos = t.pos + side * rng.uniform(*near) * np.array([np.cos(angle), np.sin(angle)])
    d.vel = t.vel + rng.normal(0, 0.5, 2)


class SyntheticSource:
    """Three frames of one synthetic night scene (train seeds only), gaps of up to ``max_gap``; with
    ``look_alike_probability`` a look-alike starts beside the target (:func:`place_look_alike_beside`),
    ``look_alike_near`` target sides away (centre to centre; below 1 the two overlap). With
    ``decoy_probability`` the search view names one of the scene's decoys (:meth:`Scene.decoy_centres`:
    a look-alike, or the background patch a camouflaged target's texture came from), so that a
    target-absent crop is centred on it: DaSiamRPN's distractor-aware hard negatives (ours:
    the held-out failures are walks onto such decoys at scores of 0.8-0.94, and random-place negatives
    seldom show one). With ``tracked_probability`` the search view also carries the target's box one frame
    before it (:func:`with_previous_box`; None while the target was hidden then)."""

    def __init__(self, width: int = 320, height: int = 240, max_gap: int = 30,
                 look_alike_probability: float = 0.0,
                 look_alike_near: tuple[float, float] | list[float] = (1.0, 2.5),
                 decoy_probability: float = 0.0, tracked_probability: float = 0.0) -> None:
        self.look_alike_probability = _check_probability("look_alike_probability", look_alike_probability)
        self.tracked_probability = _check_probability("tracked_probability", tracked_probability)
        self.decoy_probability = _check_probability("decoy_probability", decoy_probability)
        near = tuple(look_alike_near) if isinstance(look_alike_near, (tuple, list)) else ()
        if (len(near) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in near)
                or not 0.0 <= near[0] <= near[1]):
            raise DatasetError(f"look_alike_near must be [low, high] target sides with 0 <= low <= high, "
                               f"got {look_alike_near!r}")
        self.cfg = SceneConfig(width=width, height=height, min_target=6, max_target=56)
        self.max_gap = max_gap
        self.look_alike_near = (float(near[0]), float(near[1]))

    def sample(self, rng: np.random.Generator) -> list[View]:
        seed = int(rng.integers(TRAIN_SEEDS.start, TRAIN_SEEDS.stop))
        scene = Scene(seed, self.cfg, "train")
        look_alike = rng.random() < self.look_alike_probability
        # drawn only when enabled, so configs without tracked crops keep their sample streams
        tracked = bool(self.tracked_probability) and rng.random() < self.tracked_probability
        previous = None
        views: list[View] = []
        for k in range(3):
            for _ in range(40):  # advance until the target is (mostly) visible for templates
                if k:
                    for i in range(int(rng.integers(1, self.max_gap // 2 + 1)), 0, -1):
                        if k == 2 and tracked and i == 1:  # the box the frame before the search frame
                            _, previous, _ = scene.render()
                        scene.step()
                frame, box, vis = scene.render()
                need = 0.9 if k < 2 else 0.0
                if vis >= need and (k < 2 or vis > 0.3 or rng.random() < 0.1):
                    break
                if k == 0:
                    scene.target.pos = scene.cam.copy()
                    scene.occluders = []
            views.append((frame, box, bool(vis > 0.3 and np.isfinite(box).all())))
            # drawn only when enabled, so configs without decoys keep their sample streams
            if k == 2 and self.decoy_probability and rng.random() < self.decoy_probability:
                decoys = scene.decoy_centres()
                if decoys:
                    views[2] = (*views[2], decoys[int(rng.integers(len(decoys)))])
            if k == 0 and look_alike:  # after the static template, whose loop may re-centre the target
                place_look_alike_beside(scene, rng, self.look_alike_near)
        if tracked and previous is not None and np.isfinite(previous).all():
            views[2] = with_previous_box(views[2], previous)
        return views


class StillImageSource:
    """One image (natural or procedural), a random region as the target, three views of it."""

    def __init__(self, night_probability: float = 0.8) -> None:
        self.night_probability = _check_probability("night_probability", night_probability)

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
    low-light model with probability ``night_probability`` (the paper adds night datasets instead). With
    ``tracked_probability`` the search view also carries the target's box 1 to ``tracked_max_gap`` frames
    before it (after it when the sequence starts there; :func:`with_previous_box`), for a tracked crop.
    """

    def __init__(self, sequences: list[Sequence], max_gap: int = 200, night_probability: float = 0.5,
                 tracked_probability: float = 0.0, tracked_max_gap: int = 3) -> None:
        usable = [s for s in sequences if len(s.frames) >= 2]
        if not usable:
            raise DatasetError("SequenceSource needs at least one sequence with 2 or more frames")
        self.sequences = usable
        self.max_gap = max_gap
        self.night_probability = _check_probability("night_probability", night_probability)
        self.tracked_probability = _check_probability("tracked_probability", tracked_probability)
        if isinstance(tracked_max_gap, bool) or not isinstance(tracked_max_gap, int) or tracked_max_gap < 1:
            raise DatasetError(f"tracked_max_gap must be an int >= 1 (frames), got {tracked_max_gap!r}")
        self.tracked_max_gap = tracked_max_gap

    def _previous_box(self, seq: Sequence, i: int, rng: np.random.Generator) -> np.ndarray | None:
        """The valid box ``d`` frames before frame ``i`` (d drawn in 1..tracked_max_gap), else after it."""
        d = int(rng.integers(1, self.tracked_max_gap + 1))
        valid = seq.valid_mask()
        for j in (i - d, i + d):
            if 0 <= j < len(seq.frames) and valid[j]:
                return seq.ground_truth[j].astype(np.float64)
        return None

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
            # drawn only when enabled, after every other draw, so configs without tracked crops keep their streams
            if self.tracked_probability and rng.random() < self.tracked_probability:
                previous = self._previous_box(seq, idx[2], rng)
                if previous is not None:
                    views[2] = with_previous_box(views[2], previous)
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


def _read_image_list(folder: Path, pattern: str, what: str) -> list[Path]:
    files = sorted(folder.glob(pattern))
    if not files:
        raise DatasetError(f"{folder} holds no {pattern} {what} (prepare it with `matrack-rt fetch-data`)")
    return files


def paste_rgba(frame: np.ndarray, rgba: np.ndarray, x: int, y: int) -> np.ndarray | None:
    """Alpha-blend ``rgba`` into ``frame`` (in place) with its top-left at (x, y), clipped to the
    frame; returns the pasted object's box (x, y, w, h) from its alpha, or None if nothing landed."""
    h, w = frame.shape[:2]
    sh, sw = rgba.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + sw, w), min(y + sh, h)
    if x1 <= x0 or y1 <= y0:
        return None
    patch = rgba[y0 - y: y1 - y, x0 - x: x1 - x]
    a = patch[..., 3:4].astype(np.float32) / 255.0
    roi = frame[y0:y1, x0:x1]
    roi[:] = (patch[..., :3] * a + roi * (1 - a)).astype(np.uint8)
    ys, xs = np.nonzero(patch[..., 3] > 127)
    if xs.size == 0:
        return None
    return np.array([x0 + xs.min(), y0 + ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.float64)


class StampSource:
    """Real object cut-outs (``ROOT/stamps/*.png``, with alpha) moving over real photos and video
    frames (``ROOT/backgrounds/*.jpg``): exact boxes for real appearance. Between the three views the
    object moves, changes scale, turns a little and changes brightness; the camera pans; look-alike
    distractors (the same or another cut-out) appear with ``distractor_probability``; the whole frame
    goes through the low-light model with ``night_probability``. With ``decoy_probability`` the search view
    names one of those distractors as its decoy (:class:`SyntheticSource`)."""

    def __init__(self, root: str | Path, night_probability: float = 0.5, distractor_probability: float = 0.3,
                 min_side: float = 10.0, max_side: float = 110.0, width: int = 480, height: int = 360,
                 decoy_probability: float = 0.0) -> None:
        self.decoy_probability = _check_probability("decoy_probability", decoy_probability)
        self.night_probability = _check_probability("night_probability", night_probability)
        self.distractor_probability = _check_probability("distractor_probability", distractor_probability)
        root = Path(root)
        if not root.is_dir():
            raise DatasetError(f"stamp source root {root} is not a folder")
        self.stamps = _read_image_list(root / "stamps", "*.png", "cut-outs")
        self.backgrounds = _read_image_list(root / "backgrounds", "*.jpg", "backgrounds")
        self.min_side, self.max_side, self.size = min_side, max_side, (width, height)

    def _stamp(self, i: int) -> np.ndarray:
        img = cv2.imread(str(self.stamps[i]), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 3 or img.shape[2] != 4:
            raise DatasetError(f"{self.stamps[i]} is not an RGBA image")
        return img

    @staticmethod
    def _transform(rgba: np.ndarray, side: float, angle: float, gain: float, flip: bool) -> np.ndarray:
        scale = side / np.sqrt(rgba.shape[0] * rgba.shape[1])
        out = cv2.resize(rgba, None, fx=scale, fy=scale,
                         interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        if flip:
            out = out[:, ::-1]
        if angle:
            h, w = out.shape[:2]
            m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, 1.0)
            cos, sin = abs(m[0, 0]), abs(m[0, 1])
            nw, nh = int(h * sin + w * cos) + 1, int(h * cos + w * sin) + 1
            m[:, 2] += (nw - w) / 2, (nh - h) / 2
            out = cv2.warpAffine(out, m, (nw, nh), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0, 0))
        out = np.ascontiguousarray(out).copy()
        out[..., :3] = np.clip(out[..., :3] * gain, 0, 255).astype(np.uint8)
        return out

    def sample(self, rng: np.random.Generator) -> list[View]:
        w, h = self.size
        bg = cv2.imread(str(self.backgrounds[int(rng.integers(len(self.backgrounds)))]), cv2.IMREAD_COLOR)
        if bg is None:
            raise DatasetError("unreadable background image")
        # A canvas a little larger than the frame, so the camera can pan between views.
        bg = cv2.resize(bg, (int(w * 1.2), int(h * 1.2)), interpolation=cv2.INTER_AREA)
        target = self._stamp(int(rng.integers(len(self.stamps))))
        side = float(np.exp(rng.uniform(np.log(self.min_side), np.log(self.max_side))))
        pos = np.array([rng.uniform(0.1, 0.9) * w, rng.uniform(0.1, 0.9) * h])
        velocity = rng.normal(0, 0.5 * side, 2)
        distractors = []
        if rng.random() < self.distractor_probability:
            for _ in range(int(rng.integers(1, 3))):
                same = rng.random() < 0.5
                img = target if same else self._stamp(int(rng.integers(len(self.stamps))))
                distractors.append((img, side * float(np.exp(rng.normal(0, 0.2))),
                                    np.array([rng.uniform(0, w), rng.uniform(0, h)])))
        night = sample_low_light(rng) if rng.random() < self.night_probability else None
        flip = bool(rng.random() < 0.5)
        pan = np.array([rng.uniform(0, 0.2 * w), rng.uniform(0, 0.2 * h)])
        views: list[View] = []
        for k in range(3):
            if k:
                pos = pos + velocity * float(rng.uniform(0.5, 3.0)) + rng.normal(0, 0.1 * side, 2)
                side *= float(np.exp(rng.normal(0, 0.08)))
                pan = np.clip(pan + rng.normal(0, 4.0, 2), 0, [0.2 * w, 0.2 * h])
            px, py = int(pan[0]), int(pan[1])
            frame = np.ascontiguousarray(bg[py: py + h, px: px + w]).copy()
            for img, dside, dpos in distractors:
                d = self._transform(img, dside, float(rng.normal(0, 8)), float(rng.uniform(0.7, 1.3)), rng.random() < 0.5)
                paste_rgba(frame, d, int(dpos[0] - d.shape[1] / 2), int(dpos[1] - d.shape[0] / 2))
            t = self._transform(target, side, float(rng.normal(0, 6)), float(rng.uniform(0.8, 1.2)), flip)
            ys, xs = np.nonzero(t[..., 3] > 127)
            full_area = (np.ptp(xs) + 1) * (np.ptp(ys) + 1) if xs.size else 1
            box = paste_rgba(frame, t, int(pos[0] - t.shape[1] / 2), int(pos[1] - t.shape[0] / 2))
            visible = box is not None and box[2] * box[3] >= 0.5 * full_area  # at least half in view
            if night:
                frame = apply_low_light(frame, night, rng)
            views.append((frame, box if box is not None else np.full(4, np.nan), bool(visible)))
        # drawn only when enabled, after every other draw, so configs without decoys keep their streams
        if distractors and self.decoy_probability and rng.random() < self.decoy_probability:
            views[2] = (*views[2], distractors[int(rng.integers(len(distractors)))][2].copy())
        return views


def build_source(kind: str, root: str | None = None, **options) -> Source:
    if kind == "synthetic":
        return SyntheticSource(**options)
    if kind == "still":
        return StillImageSource(**options)
    if kind == "stamps":
        if not root:
            raise DatasetError("source 'stamps' needs a root (a folder made by `matrack-rt fetch-data`)")
        return StampSource(root, **options)
    if kind == "coco":
        if not root:
            raise DatasetError("source 'coco' needs a root")
        return CocoSource(root, **options)
    if kind in ("got10k", "lasot", "trackingnet", "otb", "uavdark135", "nat2021", "nat2021l", "darktrack2021", "vot"):
        if not root:
            raise DatasetError(f"source {kind!r} needs a root")
        return SequenceSource(list(load_dataset(kind, root)), **options)
    raise DatasetError(
        f"unknown source kind {kind!r}; expected synthetic, still, stamps, coco, got10k, lasot, trackingnet, "
        "otb, uavdark135, nat2021, nat2021l, darktrack2021 or vot"
    )
