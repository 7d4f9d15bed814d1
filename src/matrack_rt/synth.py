"""Deterministic synthetic nighttime tracking sequences (numpy + OpenCV only).

A scene is a large background canvas (procedural texture, or a bundled natural image when
scikit-image is installed), a textured target sprite with a random shape, look-alike distractors,
static occluders, and a camera that pans and zooms over the canvas. Each frame is rendered and then
degraded by the low-light model. Everything is driven by one seed.

Seeds: training uses seeds in ``TRAIN_SEEDS``; evaluation sets use ``EVAL_SEED_BASE`` and above, and
the two ranges never overlap (:func:`check_split`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from .errors import ConfigError
from .lowlight import LowLightParams, apply_low_light, sample_low_light

TRAIN_SEEDS = range(0, 1_000_000)
EVAL_SEED_BASE = 1_000_000
Split = Literal["train", "eval"]
Backgrounds = Literal["procedural", "natural", "mixed"]


def check_split(seed: int, split: Split) -> None:
    """Raise when a seed is used for the wrong split, so training never sees evaluation scenes."""
    if split not in ("train", "eval"):
        raise ConfigError(f"split must be 'train' or 'eval', got {split!r}")
    if (split == "train") != (seed in TRAIN_SEEDS):
        raise ConfigError(
            f"seed {seed} is not a {split} seed (train: 0..{TRAIN_SEEDS.stop - 1}, "
            f"eval: >= {EVAL_SEED_BASE})"
        )


# --- textures ------------------------------------------------------------------------------------
def procedural_texture(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Multi-octave coloured value noise plus a few bright and dark geometric structures."""
    img = np.zeros((h, w, 3), np.float32)
    for octave in range(5):
        cells = 2 ** (octave + 1)
        small = rng.random((cells + 1, cells + 1, 3)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * (0.6 ** octave)
    img = (img - img.min()) / max(float(img.max() - img.min()), 1e-6)
    img = img * rng.uniform(0.4, 1.0, 3).astype(np.float32)
    out = (img * 255).astype(np.uint8)
    for _ in range(int(rng.integers(4, 14))):  # roads, roofs, fields
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p2 = (int(p1[0] + rng.integers(-w // 3, w // 3)), int(p1[1] + rng.integers(-h // 3, h // 3)))
        if rng.random() < 0.5:
            cv2.rectangle(out, p1, p2, colour, -1)
        else:
            cv2.line(out, p1, p2, colour, int(rng.integers(2, 12)))
    return cv2.GaussianBlur(out, (3, 3), 0)


_NATURAL_CACHE: list[np.ndarray] | None = None


def natural_images() -> list[np.ndarray]:
    """Colour sample photos bundled in scikit-image's wheel (no network); [] when not installed."""
    global _NATURAL_CACHE
    if _NATURAL_CACHE is None:
        _NATURAL_CACHE = []
        try:
            import skimage  # optional: torch/train extra
        except ImportError:
            return _NATURAL_CACHE
        root = Path(os.path.dirname(skimage.__file__)) / "data"
        for name in sorted(os.listdir(root)):
            if not name.endswith((".png", ".jpg")):
                continue
            img = cv2.imread(str(root / name), cv2.IMREAD_COLOR)
            if img is not None and min(img.shape[:2]) >= 256 and img.std(axis=2).mean() > 4:
                _NATURAL_CACHE.append(img)  # colour images only (grey ones have std ~0 across BGR)
    return _NATURAL_CACHE


def background_canvas(rng: np.random.Generator, h: int, w: int, source: Backgrounds) -> np.ndarray:
    images = natural_images() if source in ("natural", "mixed") else []
    if source == "natural" and not images:
        raise ConfigError("backgrounds='natural' needs scikit-image (pip install 'matrack-rt[torch]')")
    if images and (source == "natural" or rng.random() < 0.6):
        img = images[int(rng.integers(len(images)))]
        if rng.random() < 0.5:
            img = img[:, ::-1]
        return cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    return procedural_texture(rng, h, w)


# --- sprites -------------------------------------------------------------------------------------
def _shape_mask(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    mask = np.zeros((h, w), np.uint8)
    kind = rng.integers(3)
    if kind == 0:
        cv2.ellipse(mask, (w // 2, h // 2), (max(w // 2 - 1, 1), max(h // 2 - 1, 1)), 0, 0, 360, 255, -1)
    elif kind == 1:
        mask[:] = 255
    else:
        n = int(rng.integers(5, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(0.6, 1.0, n)
        pts = np.stack([w / 2 + rad * np.cos(ang) * (w / 2 - 1), h / 2 + rad * np.sin(ang) * (h / 2 - 1)], 1)
        cv2.fillPoly(mask, [pts.astype(np.int32)], 255)
    return mask


@dataclass
class Sprite:
    texture: np.ndarray  # (h, w, 3) uint8 at scale 1
    mask: np.ndarray  # (h, w) uint8
    pos: np.ndarray  # centre in canvas coordinates
    vel: np.ndarray
    scale: float = 1.0
    scale_rate: float = 0.0
    # canvas box (x, y, w, h) the texture was cut from, or None: a target cut from its own background is
    # camouflaged there (a held-out failure, night_1000000: a slow walk onto that patch)
    origin: np.ndarray | None = None

    @property
    def base_size(self) -> np.ndarray:
        return np.array([self.texture.shape[1], self.texture.shape[0]], np.float64)


def make_target(rng: np.random.Generator, canvas: np.ndarray, min_side: int, max_side: int) -> Sprite:
    side = float(np.exp(rng.uniform(np.log(min_side), np.log(max_side))))
    aspect = float(np.exp(rng.uniform(-0.8, 0.8)))
    w, h = max(int(side * np.sqrt(aspect)), 4), max(int(side / np.sqrt(aspect)), 4)
    from_canvas = rng.random() >= 0.5
    src = canvas if from_canvas else procedural_texture(rng, 64, 64)
    y0, x0 = int(rng.integers(0, src.shape[0] - 16)), int(rng.integers(0, src.shape[1] - 16))
    patch = src[y0:y0 + max(h, 16), x0:x0 + max(w, 16)]
    origin = np.array([x0, y0, patch.shape[1], patch.shape[0]], np.float64) if from_canvas else None
    tex = cv2.resize(patch, (w, h), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    tex = np.clip(tex * rng.uniform(0.6, 1.6, 3) + rng.uniform(-40, 80, 3), 0, 255)
    if rng.random() < 0.5:  # vehicles and UAVs at night carry lights
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        cv2.circle(tex, (cx, cy), max(1, min(w, h) // 5), (255, 255, 255), -1)
    return Sprite(tex.astype(np.uint8), _shape_mask(rng, h, w), np.zeros(2), np.zeros(2), origin=origin)


def make_look_alike(rng: np.random.Generator, target: Sprite, centre: np.ndarray, spread: np.ndarray,
                    speed: float) -> Sprite:
    """A distractor with the target's shape and texture (colour x0.75-1.25), placed uniformly within
    ``spread`` px of ``centre``, moving at about ``speed`` px per frame, scale 0.8-1.2."""
    texture = np.clip(target.texture.astype(np.float32) * rng.uniform(0.75, 1.25, 3), 0, 255).astype(np.uint8)
    pos = centre + rng.uniform(-1.0, 1.0, 2) * spread
    return Sprite(texture, target.mask.copy(), pos, rng.normal(0, speed, 2), float(rng.uniform(0.8, 1.2)))


def paste(frame: np.ndarray, sprite: Sprite, centre: np.ndarray, scale: float) -> np.ndarray:
    """Alpha-paste a scaled sprite in place; returns its mask in frame coordinates (bool)."""
    fh, fw = frame.shape[:2]
    w, h = sprite.base_size * scale
    x0, y0 = centre[0] - w / 2, centre[1] - h / 2
    out = np.zeros((fh, fw), bool)
    ix0, iy0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
    ix1, iy1 = min(int(np.ceil(x0 + w)) + 1, fw), min(int(np.ceil(y0 + h)) + 1, fh)
    if ix1 <= ix0 or iy1 <= iy0:
        return out
    s = np.array([[scale, 0, x0 - ix0], [0, scale, y0 - iy0]], np.float64)
    size = (ix1 - ix0, iy1 - iy0)  # warp only the region the sprite covers
    tex = cv2.warpAffine(sprite.texture, s, size, flags=cv2.INTER_LINEAR).astype(np.float32)
    alpha = cv2.warpAffine(sprite.mask, s, size, flags=cv2.INTER_LINEAR).astype(np.float32) / 255.0
    roi = frame[iy0:iy1, ix0:ix1]
    roi[:] = (roi * (1 - alpha[..., None]) + tex * alpha[..., None]).astype(np.uint8)
    out[iy0:iy1, ix0:ix1] = alpha > 0.5
    return out


def _mask_box(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return np.full(4, np.nan)
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1], np.float64)


@dataclass
class SceneConfig:
    """Args: frame size, target size range (px, geometric mean of w and h), number of
    distractors and occluders, night strength (0..1), background source, and per-frame motion."""

    width: int = 480
    height: int = 360
    min_target: int = 6
    max_target: int = 48
    max_distractors: int = 3
    max_occluders: int = 2
    night_strength: float = 1.0
    backgrounds: Backgrounds = "mixed"
    target_speed: float = 3.0  # px per frame, typical
    camera_speed: float = 2.0
    leave_probability: float = 0.25  # chance a sequence sends the target out of the frame


@dataclass
class SyntheticSequence:
    name: str
    frames: list[np.ndarray]
    boxes: np.ndarray  # (N, 4) x, y, w, h of the visible target; NaN when fully invisible
    visible: np.ndarray  # (N,) fraction of the target's area that is visible
    meta: dict = field(default_factory=dict)


class Scene:
    """State of one synthetic scene; :meth:`step` advances it, :meth:`render` draws a frame."""

    def __init__(self, seed: int, cfg: SceneConfig, split: Split) -> None:
        check_split(seed, split)
        self.rng = np.random.default_rng(seed)
        self.cfg = cfg
        rng = self.rng
        ch, cw = int(cfg.height * 1.6), int(cfg.width * 1.6)
        self.canvas = background_canvas(rng, ch, cw, cfg.backgrounds)
        self.cam = np.array([cw / 2, ch / 2])  # centre of the view on the canvas
        self.cam_vel = rng.normal(0, cfg.camera_speed / 2, 2)
        self.zoom = 1.0
        self.zoom_rate = rng.normal(0, 0.002)
        self.target = make_target(rng, self.canvas, cfg.min_target, cfg.max_target)
        self.target.pos = self.cam + rng.uniform(-0.3, 0.3, 2) * [cfg.width, cfg.height]
        self.target.vel = rng.normal(0, cfg.target_speed, 2)
        self.target.scale_rate = rng.normal(0, 0.004)
        self.distractors = [make_look_alike(rng, self.target, self.cam, 0.45 * np.array([cfg.width, cfg.height]),
                                            cfg.target_speed)
                            for _ in range(int(rng.integers(0, cfg.max_distractors + 1)))]
        self.occluders = []
        for _ in range(int(rng.integers(0, cfg.max_occluders + 1))):
            ow, oh = rng.uniform(0.05, 0.2) * cfg.width, rng.uniform(0.1, 0.5) * cfg.height
            oc = self.cam + rng.uniform(-0.35, 0.35, 2) * [cfg.width, cfg.height]
            self.occluders.append((oc, np.array([ow, oh]), tuple(int(c) for c in rng.integers(0, 200, 3))))
        self.leave = rng.random() < cfg.leave_probability
        self.night = sample_low_light(rng, cfg.night_strength)
        self.t = 0

    def step(self) -> None:
        rng, cfg = self.rng, self.cfg
        self.t += 1
        self.cam_vel = 0.95 * self.cam_vel + rng.normal(0, cfg.camera_speed * 0.1, 2)
        self.cam = self.cam + self.cam_vel
        margin = np.array([self.canvas.shape[1], self.canvas.shape[0]]) * 0.25 + 1
        self.cam = np.clip(self.cam, margin, margin * 3)  # view stays on the canvas
        self.zoom = float(np.clip(self.zoom * (1 + self.zoom_rate), 0.7, 1.4))
        for s in [self.target, *self.distractors]:
            s.vel = 0.9 * s.vel + rng.normal(0, cfg.target_speed * 0.3, 2)
            s.pos = s.pos + s.vel
            s.scale = float(np.clip(s.scale * (1 + s.scale_rate), 0.5, 2.0))
        # Keep the target near the view unless this sequence sends it out (and back).
        rel = (self.target.pos - self.cam) / [cfg.width / 2, cfg.height / 2]
        if self.leave and 20 <= self.t < 35:
            self.target.vel = self.target.vel + np.sign(rel + 1e-6) * 1.5
        else:
            self.target.vel = self.target.vel - 0.5 * rel * (np.abs(rel) > 0.6)

    def view_transform(self) -> np.ndarray:
        cfg, z = self.cfg, self.zoom
        return np.array([[z, 0, cfg.width / 2 - z * self.cam[0]], [0, z, cfg.height / 2 - z * self.cam[1]]])

    def to_view(self, point: np.ndarray, m: np.ndarray | None = None) -> np.ndarray:
        """A canvas point in frame pixels (``m``: :meth:`view_transform`, if already at hand)."""
        m = self.view_transform() if m is None else m
        return m[:, :2] @ point + m[:, 2]

    def decoy_centres(self) -> list[np.ndarray]:
        """Frame points (x, y) where something looks like the target in the current view: the look-alikes'
        centres and, for a target whose texture was cut from the background (:attr:`Sprite.origin`), that
        patch's centre; only points inside the frame. Hard negatives for training (sources.py)."""
        m = self.view_transform()
        points = [self.to_view(d.pos, m) for d in self.distractors]
        origin = self.target.origin
        if origin is not None:
            points.append(self.to_view(origin[:2] + origin[2:] / 2, m))
        w, h = self.cfg.width, self.cfg.height
        return [p for p in points if 0 <= p[0] < w and 0 <= p[1] < h]

    def render(self, night: LowLightParams | None = None) -> tuple[np.ndarray, np.ndarray, float]:
        """One frame (BGR uint8), the target box (NaN if invisible) and the visible fraction."""
        cfg = self.cfg
        m = self.view_transform()
        frame = cv2.warpAffine(self.canvas, m, (cfg.width, cfg.height), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)
        for d in self.distractors:
            paste(frame, d, self.to_view(d.pos, m), d.scale * self.zoom)
        t = self.target
        full = np.zeros(frame.shape[:2], bool)
        tgt_mask = paste(frame, t, self.to_view(t.pos, m), t.scale * self.zoom)
        # full-size mask (ignoring frame borders) for the visible fraction
        area = float(np.prod(t.base_size * t.scale * self.zoom)) * (t.mask > 127).mean()
        for centre, size, colour in self.occluders:
            c, s = self.to_view(centre, m), size * self.zoom
            p1, p2 = (c - s / 2).astype(int), (c + s / 2).astype(int)
            cv2.rectangle(frame, tuple(int(v) for v in p1), tuple(int(v) for v in p2), colour, -1)
            full[max(p1[1], 0):max(p2[1] + 1, 0), max(p1[0], 0):max(p2[0] + 1, 0)] = True
        visible_mask = tgt_mask & ~full
        visible = float(visible_mask.sum()) / max(area, 1.0)
        box = _mask_box(visible_mask)
        frame = apply_low_light(frame, night or self.night, self.rng)
        return frame, box, min(visible, 1.0)


def make_sequence(seed: int, n_frames: int = 120, cfg: SceneConfig | None = None,
                  split: Split = "eval") -> SyntheticSequence:
    """A seeded sequence; the first frame always shows the target fully (trackers start there)."""
    if n_frames < 2:
        raise ConfigError(f"n_frames must be >= 2, got {n_frames}")
    cfg = cfg or SceneConfig()
    scene = Scene(seed, cfg, split)
    frames, boxes, vis = [], [], []
    for i in range(n_frames):
        if i:
            scene.step()
        frame, box, v = scene.render()
        if i == 0 and not v > 0.9:  # re-place the target at the view centre if it starts hidden
            scene.target.pos = scene.cam.copy()
            scene.occluders = [o for o in scene.occluders if np.any(np.abs(o[0] - scene.cam) > o[1])]
            frame, box, v = scene.render()
        frames.append(frame)
        boxes.append(box)
        vis.append(v)
    return SyntheticSequence(f"night_{seed:07d}", frames, np.array(boxes), np.array(vis),
                             {"seed": seed, "leaves_frame": scene.leave})


def write_sequence(root: str | Path, seq: SyntheticSequence) -> None:
    """Write in the UAVDark135 layout: ``data_seq/<name>/00001.jpg`` and ``anno/<name>.txt``."""
    root = Path(root)
    img_dir = root / "data_seq" / seq.name
    img_dir.mkdir(parents=True, exist_ok=True)
    for i, frame in enumerate(seq.frames, 1):
        cv2.imwrite(str(img_dir / f"{i:05d}.jpg"), frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
    (root / "anno").mkdir(parents=True, exist_ok=True)
    lines = [",".join("NaN" if np.isnan(v) else f"{v:.2f}" for v in b) for b in seq.boxes]
    (root / "anno" / f"{seq.name}.txt").write_text("\n".join(lines) + "\n")


def write_dataset(root: str | Path, n_sequences: int, n_frames: int = 120, first_seed: int = EVAL_SEED_BASE,
                  cfg: SceneConfig | None = None) -> list[str]:
    """A synthetic night benchmark (eval seeds only) in the UAVDark135 layout; returns the names."""
    names = []
    for k in range(n_sequences):
        seq = make_sequence(first_seed + k, n_frames, cfg, split="eval")
        write_sequence(root, seq)
        names.append(seq.name)
    return names
