"""Pure geometry of the tracker: crops, Hanning window, peak decoding, mapping boxes back.

Box convention everywhere: ``(x, y, w, h)`` in pixels, (x, y) the top-left corner, 0-based,
continuous coordinates (the pixel with index i covers [i, i + 1)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class CropInfo:
    """Where a square crop lies in the frame: top-left ``(x0, y0)`` and ``scale`` = out px per frame px."""

    x0: float
    y0: float
    scale: float
    out_size: int

    def to_frame(self, box_crop: np.ndarray) -> np.ndarray:
        """Crop-pixel box (x, y, w, h) -> frame-pixel box."""
        b = np.asarray(box_crop, np.float64)
        return np.array([b[0] / self.scale + self.x0, b[1] / self.scale + self.y0,
                         b[2] / self.scale, b[3] / self.scale])

    def to_crop(self, box: np.ndarray) -> np.ndarray:
        """Frame-pixel box -> crop-pixel box."""
        b = np.asarray(box, np.float64)
        return np.array([(b[0] - self.x0) * self.scale, (b[1] - self.y0) * self.scale,
                         b[2] * self.scale, b[3] * self.scale])


def crop_info(box, factor: float, out_size: int, min_side: int = 0) -> CropInfo:
    """OSTrack's ``sample_target`` region: a square of side ceil(sqrt(w*h) * factor) centred on the
    box, at least ``min_side`` px (ours, ``MATrackConfig.search_min_side``; 0 = OSTrack's rule).
    Unlike OSTrack the corner is not rounded: warpAffine samples sub-pixel positions for free."""
    x, y, w, h = (float(v) for v in box)
    side = math.ceil(math.sqrt(w * h) * factor)
    side = max(side, min_side, 1)
    return CropInfo(x + 0.5 * w - 0.5 * side, y + 0.5 * h - 0.5 * side, out_size / side, out_size)


def lost_search_scale(lost_frames: int, growth: float, max_scale: float) -> float:
    """Multiple of the search side after ``lost_frames`` consecutive lost frames: ``growth`` per
    frame, at most ``max_scale`` (DaSiamRPN's local-to-global search: a lost target is looked for in
    a region that widens each frame instead of only where it was last seen). 1 while tracking (and
    for ``lost_frames`` <= 0, so a caller may subtract a delay)."""
    if lost_frames <= 0 or growth <= 1 or max_scale <= 1:
        return 1.0
    n = min(lost_frames, math.ceil(math.log(max_scale) / math.log(growth)))  # bounded: no overflow on long losses
    return min(growth**n, max_scale)


VELOCITY_MOMENTUM = 0.5  # weight of the old estimate: the last two or three displacements dominate


def update_velocity(velocity: np.ndarray, old_box, new_box, frames: int = 1,
                    momentum: float = VELOCITY_MOMENTUM) -> np.ndarray:
    """The box centre's velocity (px per frame, an exponential average) after it moved from ``old_box``
    to ``new_box`` over ``frames`` frames; at most one side of ``new_box`` per frame, since a larger step
    is a jump onto something else rather than motion the search region could have followed."""
    old, new = np.asarray(old_box, np.float64), np.asarray(new_box, np.float64)
    step = ((new[:2] + new[2:] / 2) - (old[:2] + old[2:] / 2)) / max(frames, 1)
    v = momentum * np.asarray(velocity, np.float64) + (1 - momentum) * step
    side = math.sqrt(max(new[2] * new[3], 0.0))
    speed = float(np.hypot(*v))
    return v * (side / speed) if speed > side else v


def coasted_box(box, velocity: np.ndarray, lost_frames: int, coast: int) -> np.ndarray:
    """Where to centre the search region while the target is lost: ``box`` (the last one found) moved on
    along ``velocity`` by the frames since it was found (``lost_frames`` + 1), at most ``coast`` frames'
    worth; ``box`` itself while tracking (``lost_frames`` 0) and when ``coast`` is 0. A Kalman tracker's
    prediction through an occlusion, with a constant velocity and no measurement."""
    b = np.asarray(box, np.float64)
    if lost_frames <= 0 or coast <= 0:
        return b
    return led_box(b, velocity, min(lost_frames + 1, coast))


def led_box(box, velocity: np.ndarray, lead: float) -> np.ndarray:
    """Where to centre the search region while the target is tracked: ``box`` moved on by ``lead`` x the
    centre's ``velocity`` (px per frame), a constant-velocity guess of where it is now (ours; OSTrack centres
    on the last box). ``lead`` 0: ``box`` itself."""
    b = np.asarray(box, np.float64)
    if lead == 0:
        return b
    shift = float(lead) * np.asarray(velocity, np.float64)
    return np.array([b[0] + shift[0], b[1] + shift[1], b[2], b[3]])


def scan_centres(width: int, height: int, side: float, overlap: float = 0.25) -> list[tuple[float, float]]:
    """Centres of square regions of ``side`` px that tile a ``width`` x ``height`` frame row by row,
    neighbours overlapping by ``overlap`` of a side (one centre on an axis the side already covers).
    The tracker's global search for a lost target visits one region per frame (ours; DaSiamRPN
    searches the whole frame at once, which costs a frame's worth of crops every frame)."""
    if side <= 0 or not 0 <= overlap < 1:
        raise ValueError(f"side must be > 0 and overlap in [0, 1), got {side}, {overlap}")

    def axis(n: int) -> list[float]:
        if side >= n:
            return [n / 2]
        k = math.ceil((n - side) / (side * (1 - overlap)) - 1e-9) + 1
        return [float(v) for v in np.linspace(side / 2, n - side / 2, k)]

    return [(x, y) for y in axis(height) for x in axis(width)]


def crop(frame: np.ndarray, info: CropInfo, border_value: int = 0, out: np.ndarray | None = None) -> np.ndarray:
    """Crop + pad + resize in one ``cv2.warpAffine`` (pixel-centre convention of ``cv2.resize``).

    Pixels outside the frame are ``border_value`` (OSTrack pads with zeros). ``out``: a contiguous
    (out_size, out_size, 3) uint8 array to write into (a row of a batch buffer), returned."""
    s = info.scale
    # dst pixel centre (j + 0.5) = s * (src centre (i + 0.5) - x0)
    m = np.array([[s, 0.0, s * (0.5 - info.x0) - 0.5], [0.0, s, s * (0.5 - info.y0) - 0.5]], np.float64)
    return cv2.warpAffine(
        frame, m, (info.out_size, info.out_size), dst=out, flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT, borderValue=(border_value,) * 3,
    )


def hanning_window(size: int, power: float = 1.0) -> np.ndarray:
    """OSTrack's window: outer product of 0.5 (1 - cos(2 pi k / (size + 1))), k = 1..size, raised to ``power``.

    ``power`` 1 is OSTrack's window; below 1 it is flatter (0: no window). Ours: OSTrack's maps are 16 or 24
    cells wide, ours 7 or 8, where its edge cells weigh 0.12-0.15 although they lie only 1.5 target sides
    from the centre; the power is chosen on validation data (README deviation 31)."""
    if isinstance(power, bool) or not isinstance(power, (int, float)) or not math.isfinite(power) or power < 0:
        raise ValueError(f"window power must be a finite number >= 0, got {power!r}")
    h = (np.hanning(size + 2)[1:-1] ** float(power)).astype(np.float32)  # power 1: the same floats as before
    return np.outer(h, h)


def size_change_penalty(size: np.ndarray, previous_wh: np.ndarray, k: float) -> np.ndarray:
    """SiamRPN's scale and aspect-change penalty over the cells of a size map: exp(-(r * s - 1) * k), with s the
    change of the padded size sqrt((w + p)(h + p)), p = (w + h) / 2, and r the change of aspect ratio, each as
    max(x, 1 / x), from ``previous_wh`` (the last box, in the size map's units) to each cell's predicted (w, h).
    1 where the size stays, smaller the more it would jump: a distractor of another size must score higher."""
    def padded(w, h):
        pad = (w + h) * 0.5
        return np.sqrt((w + pad) * (h + pad))

    w, h = np.maximum(size[0], 1e-6), np.maximum(size[1], 1e-6)
    pw, ph = max(float(previous_wh[0]), 1e-6), max(float(previous_wh[1]), 1e-6)
    s = padded(w, h) / padded(pw, ph)
    r = (pw / ph) / (w / h)
    return np.exp(-(np.maximum(r, 1 / r) * np.maximum(s, 1 / s) - 1) * k).astype(np.float32)


def decode_peak(score: np.ndarray, size: np.ndarray, offset: np.ndarray,
                window: np.ndarray | None = None, rank_weight: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Box at the peak of the (windowed) score map, in crop-normalized units [0, 1].

    Args:
        score: (F, F) score map in [0, 1]; size: (2, F, F) w, h; offset: (2, F, F) sub-cell x, y.
        window: optional (F, F) multiplier applied before the peak is taken.
        rank_weight: optional (F, F) multiplier that only ranks the cells (a size-change penalty): the
            returned value stays the windowed score at the chosen cell, so a lost threshold reads the same.
    Returns: ``(cx, cy, w, h)``, the windowed peak value, and the raw score at the peak.
    """
    f = score.shape[-1]
    windowed = score * window if window is not None else score
    idx = int(np.argmax(windowed * rank_weight if rank_weight is not None else windowed))
    iy, ix = divmod(idx, f)
    cx = (ix + float(offset[0, iy, ix])) / f
    cy = (iy + float(offset[1, iy, ix])) / f
    box = np.array([cx, cy, float(size[0, iy, ix]), float(size[1, iy, ix])])
    return box, float(windowed.flat[idx]), float(score[iy, ix])


def cxcywh_to_xywh(b) -> np.ndarray:
    return np.array([b[0] - b[2] / 2, b[1] - b[3] / 2, b[2], b[3]], np.float64)


def clip_box(box, width: int, height: int, margin: float) -> np.ndarray:
    """Keep at least ``margin`` px of the box inside the frame, and w, h >= margin (OSTrack's
    ``clip_box``; OSTrack uses 10 px, too much for UAV targets of a few pixels)."""
    x, y, w, h = (float(v) for v in box)
    m = min(margin, width, height)
    x1 = min(max(x, 0.0), width - m)
    y1 = min(max(y, 0.0), height - m)
    x2 = min(max(x + w, x1 + m), float(width))
    y2 = min(max(y + h, y1 + m), float(height))
    return np.array([x1, y1, x2 - x1, y2 - y1])


def rect_from_box(box) -> tuple[int, int, int, int]:
    """A float (x, y, w, h) as OpenCV's integer Rect: each value rounded (cvRound), so it goes into
    ``cv2.rectangle(image, rect, colour)`` as OpenCV's trackers' results do."""
    return tuple(int(round(float(v))) for v in box)  # type: ignore[return-value]
