"""Training samples: crops of a (static, dynamic, search) triplet with the usual tracking jitter.

Crops use the runtime's own ``geometry.crop`` so training and inference see identical pixels.
Sample ``i`` of a run is a pure function of ``(seed, i)``; ranks of a distributed run take disjoint
slices of the same global index stream, so one process with batch B*world sees the same samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..config import MATrackConfig
from ..errors import ConfigError
from ..geometry import crop, crop_info
from .sources import Source, View


@dataclass(frozen=True)
class JitterConfig:
    """OSTrack's defaults: search scale jitter 0.25 and centre jitter 3; templates unjittered."""

    search_scale: float = 0.25
    search_center: float = 3.0
    template_scale: float = 0.0
    template_center: float = 0.0
    # ours: the dynamic template's own jitter. At run time it is cropped on the tracker's
    # box, whose error on validation frames with IoU > 0.5 is a log-size std of ~0.13 and a centre offset of
    # ~0.25 target sides (uniform width); the static template comes from the user's box. None: as the static one.
    dynamic_template_scale: float | None = None
    dynamic_template_center: float | None = None
    flip_probability: float = 0.5
    blur_probability: float = 0.1
    color_jitter: float = 0.2  # per-crop brightness/contrast/channel-gain jitter amplitude
    negative_probability: float = 0.0  # search crop away from the target (NTC stage)
    # ours: with this probability the search region is widened by U(1, wide_max_scale), its
    # floor and centre jitter with it, as the tracker widens it for a lost target (LostSearch). Measured
    # before it: at 3x the shipped model found a visible target in 6% of regions (75% at 1x, 47% at 2x).
    wide_probability: float = 0.0
    wide_max_scale: float = 3.0

    def __post_init__(self) -> None:
        for name in ("flip_probability", "blur_probability", "negative_probability", "wide_probability"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ConfigError(f"jitter.{name} must be a probability in [0, 1], got {v!r}")
        for name in ("search_scale", "search_center", "template_scale", "template_center", "color_jitter",
                     "dynamic_template_scale", "dynamic_template_center"):
            v = getattr(self, name)
            if v is None and name.startswith("dynamic_"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ConfigError(f"jitter.{name} must be a finite number >= 0, got {v!r}")
        v = self.wide_max_scale
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 1:
            raise ConfigError(f"jitter.wide_max_scale must be a finite number >= 1, got {v!r}")

    @property
    def dynamic_scale(self) -> float:
        return self.template_scale if self.dynamic_template_scale is None else self.dynamic_template_scale

    @property
    def dynamic_center(self) -> float:
        return self.template_center if self.dynamic_template_center is None else self.dynamic_template_center


def _jittered_box(box: np.ndarray, scale: float, center: float, rng: np.random.Generator) -> np.ndarray:
    size = box[2:] * np.exp(rng.standard_normal(2) * scale)
    max_off = np.sqrt(np.prod(size)) * center
    c = box[:2] + box[2:] / 2 + max_off * (rng.random(2) - 0.5)
    return np.concatenate([c - size / 2, size])


def _safe_box(box: np.ndarray, frame: np.ndarray) -> np.ndarray:
    if np.isfinite(box).all() and box[2] > 0 and box[3] > 0:
        return box
    h, w = frame.shape[:2]
    return np.array([w / 4, h / 4, w / 8, h / 8])


# A tracked crop (ours) is centred on the target's box a frame or a few earlier, as the tracker
# centres its region on the last box, so the target sits where its own motion put it and the background
# around its last place is what the region shows. Only the tracker's own box error is added: scale and
# centre jitter much smaller than OSTrack's (0.25, 3), whose offsets (up to 1.5 target sides) are
# uniform rather than the motion a real sequence has.
TRACKED_SCALE_JITTER = 0.05
TRACKED_CENTER_JITTER = 0.5


def make_sample(views: list[View], cfg: MATrackConfig, jit: JitterConfig, rng: np.random.Generator) -> dict:
    (fs, bs, _), (fd, bd, _), (fx, bx, visible, *extra) = views
    decoy = extra[0] if extra else None
    previous = extra[1] if len(extra) > 1 else None
    bs, bd = _safe_box(bs, fs), _safe_box(bd, fd)
    negative = rng.random() < jit.negative_probability
    ref = _safe_box(bx, fx)
    search_scale, search_center = jit.search_scale, jit.search_center
    if negative and decoy is not None:  # centre the search crop on the decoy, the region sized as for the target
        ref = np.array([decoy[0] - ref[2] / 2, decoy[1] - ref[3] / 2, ref[2], ref[3]])
    elif negative:  # centre the search crop on a random place of the frame instead of the target
        h, w = fx.shape[:2]
        side = np.sqrt(ref[2] * ref[3])
        ref = np.array([rng.uniform(0, w - side), rng.uniform(0, h - side), ref[2], ref[3]])
    elif previous is not None:  # a tracked crop (above)
        ref = _safe_box(np.asarray(previous, np.float64), fx)
        search_scale, search_center = TRACKED_SCALE_JITTER, TRACKED_CENTER_JITTER
    # drawn only when enabled, so configs without wide crops keep their sample streams
    widen = 1.0
    if jit.wide_probability and rng.random() < jit.wide_probability:
        widen = float(rng.uniform(1.0, jit.wide_max_scale))
    crops = []
    for frame, box, size, factor, min_side, sj, cj in (
        (fs, bs, cfg.template_size, cfg.template_factor, cfg.template_min_side, jit.template_scale,
         jit.template_center),
        (fd, bd, cfg.template_size, cfg.template_factor, cfg.template_min_side, jit.dynamic_scale,
         jit.dynamic_center),
        (fx, ref, cfg.search_size, cfg.search_factor * widen, round(cfg.search_min_side * widen), search_scale,
         search_center * widen),
    ):
        info = crop_info(_jittered_box(box, sj, cj, rng), factor, size, min_side)
        img = crop(frame, info)
        if jit.color_jitter:
            gain = 1.0 + jit.color_jitter * rng.uniform(-1, 1, 3)
            img = np.clip(img * gain + 20 * jit.color_jitter * rng.uniform(-1, 1), 0, 255).astype(np.uint8)
        if rng.random() < jit.blur_probability:
            img = cv2.GaussianBlur(img, (3, 3), float(rng.uniform(0.3, 1.2)))
        crops.append((img, info))
    search_info = crops[2][1]
    target = search_info.to_crop(bx) / cfg.search_size if np.isfinite(bx).all() else np.full(4, np.nan)
    cx, cy = target[0] + target[2] / 2, target[1] + target[3] / 2
    inside = bool(np.isfinite(target).all() and 0 <= cx < 1 and 0 <= cy < 1)
    visible = bool(visible and inside)
    imgs = [c[0] for c in crops]
    if rng.random() < jit.flip_probability:
        imgs = [np.ascontiguousarray(i[:, ::-1]) for i in imgs]
        cx = 1.0 - cx
    box_cxcywh = np.array([cx, cy, target[2], target[3]], np.float32) if visible else np.zeros(4, np.float32)
    return {
        "template_static": torch.from_numpy(imgs[0]),
        "template_dynamic": torch.from_numpy(imgs[1]),
        "search": torch.from_numpy(imgs[2]),
        "box": torch.from_numpy(box_cxcywh),
        "visible": torch.tensor(float(visible)),
    }


class PairDataset(torch.utils.data.Dataset):
    """Index -> sample, deterministic in ``(seed, index)``; sources drawn by weight."""

    def __init__(self, sources: list[tuple[Source, float]], cfg: MATrackConfig, jitter: JitterConfig,
                 seed: int, length: int = 10**9) -> None:
        self.sources = [s for s, _ in sources]
        w = np.array([w for _, w in sources], np.float64)
        self.weights = w / w.sum()
        self.cfg, self.jitter, self.seed, self.length = cfg, jitter, seed, length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        rng = np.random.default_rng([self.seed, index])
        source = self.sources[int(rng.choice(len(self.sources), p=self.weights))]
        return make_sample(source.sample(rng), self.cfg, self.jitter, rng)


class ShardedSampler(torch.utils.data.Sampler):
    """Global sample stream ``start, start+1, ...`` in batches of ``batch * world``; rank r takes the
    r-th slice of each global batch."""

    def __init__(self, batch: int, rank: int, world: int, start_step: int = 0) -> None:
        self.batch, self.rank, self.world, self.start_step = batch, rank, world, start_step

    def __iter__(self):
        step = self.start_step
        while True:
            base = step * self.batch * self.world + self.rank * self.batch
            yield from range(base, base + self.batch)
            step += 1
