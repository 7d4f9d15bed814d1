"""Pseudo-labelled tracking sequences from unlabeled video (more real appearance to train on).

A teacher tracker (NanoTrack v2 through ``cv2.TrackerNano``, Apache-2.0) follows objects that move in
the clip; a track is kept only if it survives a forward-backward check: tracking the same frames
backwards from the track's last box must come back to where the forward track was, frame by frame
(the check of Kalal et al.'s forward-backward error, on boxes: the median IoU between the two tracks and
the IoU at the first frame must both reach ``min_iou``). Start boxes come from background subtraction
(OpenCV's MOG2), so nothing is labelled by hand. Each kept track is written as an OTB sequence
(``<name>/img/0001.jpg`` + ``groundtruth_rect.txt``, 1-based boxes as OTB writes them), ready for a
``kind = "otb"`` training source. A teacher that stops on the background passes a forward-backward
check trivially (both tracks stand still), so the track's last box must also still cover moving pixels
(``min_foreground`` of its area in the background model's mask).

    matrack-rt pseudo-label OUT --video clip.avi [--video more.mp4] [--teacher ../shared/peers/nanotrack_v2]
"""

from __future__ import annotations

import itertools
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError
from ..eval.metrics import overlap_ratio
from .prepare import video_frames

Box = tuple[float, float, float, float]


@dataclass(frozen=True)
class PseudoLabelConfig:
    """Args: frames per track, frames between track starts, the forward-backward IoU a track must
    keep, the least start-box area (px), at most this many tracks per start frame, and the frames the
    background model learns from before the first start."""

    length: int = 60
    stride: int = 60
    min_iou: float = 0.6
    min_area: int = 150
    per_start: int = 2
    warmup: int = 20
    min_foreground: float = 0.2

    def __post_init__(self) -> None:
        for key in ("length", "stride", "min_area", "per_start", "warmup"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < (2 if key == "length" else 1):
                raise DatasetError(f"pseudo-label {key} must be an int >= {2 if key == 'length' else 1}, got {v!r}")
        for key in ("min_iou", "min_foreground"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not 0.0 < v <= 1.0:
                raise DatasetError(f"pseudo-label {key} must be in (0, 1], got {v!r}")


def forward_backward_ok(forward: np.ndarray, backward: np.ndarray, min_iou: float) -> bool:
    """``backward[i]`` is the backward track's box for the frame of ``forward[i]`` (already reversed
    into forward order). Kept when the median IoU and the IoU at the first frame both reach ``min_iou``."""
    forward, backward = np.asarray(forward, np.float64), np.asarray(backward, np.float64)
    if forward.shape != backward.shape or forward.ndim != 2 or forward.shape[1] != 4 or len(forward) < 2:
        raise ValueError(f"tracks must be two (N >= 2, 4) arrays of one shape, got {forward.shape} and {backward.shape}")
    iou = overlap_ratio(backward, forward)
    iou = np.where(iou < 0, 0.0, iou)  # a degenerate forward box counts as a miss
    return bool(np.median(iou) >= min_iou and iou[0] >= min_iou)


def moving_boxes(mask: np.ndarray, min_area: int, limit: int) -> list[Box]:
    """The ``limit`` largest blobs of a foreground mask (uint8, 255 = moving), as (x, y, w, h), away
    from the frame border (a box cut by the border would teach a wrong extent)."""
    clean = cv2.morphologyEx((mask > 127).astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    clean = cv2.dilate(clean, np.ones((5, 5), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(clean)
    h, w = mask.shape[:2]
    blobs = []
    for x, y, bw, bh, area in stats[1:n]:
        if area >= min_area and x > 1 and y > 1 and x + bw < w - 1 and y + bh < h - 1:
            blobs.append((int(area), (float(x), float(y), float(bw), float(bh))))
    return [b for _, b in sorted(blobs, key=lambda t: -t[0])[:limit]]


def foreground_fraction(mask: np.ndarray, box) -> float:
    """Share of ``box`` (x, y, w, h; clipped to the frame) that the foreground mask marks as moving."""
    h, w = mask.shape[:2]
    x0, y0 = max(int(round(box[0])), 0), max(int(round(box[1])), 0)
    x1, y1 = min(int(round(box[0] + box[2])), w), min(int(round(box[1] + box[3])), h)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float((mask[y0:y1, x0:x1] > 127).mean())


def _track(teacher: Callable[[], object], frames: list[np.ndarray], box: Box) -> np.ndarray:
    t = teacher()
    t.init(frames[0], box)
    return np.array([box, *(t.track(f) for f in frames[1:])], np.float64)


def pseudo_tracks(frames: list[np.ndarray], teacher: Callable[[], object],
                  cfg: PseudoLabelConfig = PseudoLabelConfig()) -> list[tuple[int, np.ndarray]]:
    """``(start frame, boxes)`` of every track that passes the forward-backward check. ``teacher()``
    makes a fresh tracker with ``init(frame, box)`` and ``track(frame) -> box``."""
    if len(frames) < cfg.warmup + cfg.length:
        return []
    subtractor = cv2.createBackgroundSubtractorMOG2(history=cfg.warmup * 5, detectShadows=False)
    masks = [subtractor.apply(f) for f in frames]
    kept = []
    for start in range(cfg.warmup, len(frames) - cfg.length + 1, cfg.stride):
        clip = frames[start:start + cfg.length]
        for box in moving_boxes(masks[start], cfg.min_area, cfg.per_start):
            forward = _track(teacher, clip, box)
            backward = _track(teacher, clip[::-1], tuple(forward[-1]))[::-1]
            if (forward_backward_ok(forward, backward, cfg.min_iou)
                    and foreground_fraction(masks[start + cfg.length - 1], forward[-1]) >= cfg.min_foreground):
                kept.append((start, forward))
    return kept


def read_video(path: str | Path, max_frames: int = 2000) -> list[np.ndarray]:
    """Every frame of a video file (at most ``max_frames``); an unreadable file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"video not found: {path}")
    frames = [f for _, f in itertools.islice(video_frames(path), max_frames)]
    if len(frames) < 2:
        raise DatasetError(f"{path}: no readable video frames (expected a video file OpenCV can decode)")
    return frames


def write_otb_sequence(folder: Path, frames: list[np.ndarray], boxes: np.ndarray) -> None:
    (folder / "img").mkdir(parents=True)
    for i, f in enumerate(frames, 1):
        cv2.imwrite(str(folder / "img" / f"{i:04d}.jpg"), f, [cv2.IMWRITE_JPEG_QUALITY, 95])
    one_based = boxes + np.array([1, 1, 0, 0])  # OTB's convention, as ../shared/data/real writes it
    (folder / "groundtruth_rect.txt").write_text("\n".join(",".join(f"{v:.1f}" for v in b) for b in one_based) + "\n")


def pseudo_label_videos(out: str | Path, videos: list[str | Path], teacher: Callable[[], object],
                        cfg: PseudoLabelConfig = PseudoLabelConfig()) -> list[str]:
    """Write every kept track of every video under ``out`` (OTB layout); returns the sequence names.
    ``out`` appears whole or not at all: it is built beside itself and renamed at the end, and an
    existing ``out`` is refused."""
    out = Path(out)
    if out.exists():
        raise DatasetError(f"{out} exists; choose a new folder (nothing was written)")
    if not videos:
        raise DatasetError("no videos given (--video FILE)")
    clips = [(Path(v), read_video(v)) for v in videos]  # every file checked before anything is written
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=out.name + ".part-", dir=out.parent))
    try:
        names = []
        for path, frames in clips:
            for k, (start, boxes) in enumerate(pseudo_tracks(frames, teacher, cfg)):
                name = f"{path.stem}_{start:05d}_{k}"
                write_otb_sequence(tmp / name, frames[start:start + len(boxes)], boxes)
                names.append(name)
        if not names:
            raise DatasetError(f"no track passed the forward-backward check (min_iou {cfg.min_iou}) in "
                               f"{', '.join(str(p) for p, _ in clips)}; nothing was written")
        tmp.rename(out)
        return names
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def nanotrack_teacher(folder: str | Path) -> Callable[[], object]:
    """NanoTrack v2 (``cv2.TrackerNano``) from a folder with its backbone and head ONNX files."""
    from ..eval.trackers import TrackerSpec

    spec = TrackerSpec("nano", str(folder))
    spec.build()  # the files are checked now, before any video is read
    return spec.build
