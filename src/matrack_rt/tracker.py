"""The tracker: ``Tracker.init(frame, box)`` then ``Tracker.track(frame)`` per frame.

Frames are OpenCV images: (H, W, 3) uint8 in **BGR** order. Grayscale (H, W) / (H, W, 1) and BGRA
(H, W, 4) uint8 frames are converted; float and other dtypes are rejected (their value range is
ambiguous). A frame whose size differs from the one given to ``init`` is rejected: re-``init``
after a resolution change. Boxes are ``(x, y, w, h)`` in pixels, 0-based top-left, floats.

Thread safety: a ``Tracker`` instance holds per-target state and is **not** thread-safe; use one
instance per target and thread. Instances may share one loaded model (``OnnxModel``) across
threads: onnxruntime sessions are safe for concurrent ``run`` calls.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from typing import Protocol

import cv2
import numpy as np

from .errors import (
    BoxTypeError, ConfigError, FrameTypeError, InvalidBoxError, InvalidFrameError, ModelFileError,
    NotInitializedError,
)
from .geometry import (
    CropInfo, clip_box, coasted_box, crop, crop_info, cxcywh_to_xywh, decode_peak, hanning_window, led_box,
    lost_search_scale, rect_from_box, scan_centres, size_change_penalty, update_velocity,
)
from .loader import default_model_path, onnx_model, shared_default_model
from .session import LostSearch, ModelMetadata, check_runtime_setting, encode_templates

DEFAULT_LOST_THRESHOLD = 0.2


class Backend(Protocol):
    """What the tracker needs of a model: its metadata and the two graphs (``matrack_rt.graph_io``)."""

    metadata: ModelMetadata

    def run_graph1(self, template_tokens: np.ndarray, search: np.ndarray) -> dict[str, np.ndarray]: ...

    def run_ntc(self, search_tokens: np.ndarray, dynamic_tokens: np.ndarray, template_static: np.ndarray,
                template_dynamic: np.ndarray) -> tuple[float, np.ndarray]: ...


@dataclass(frozen=True)
class TrackResult:
    """One frame's answer.

    Attributes:
        box: (x, y, w, h) floats in frame pixels (the previous box when ``ok`` is False).
        score: peak of the (windowed) score map in [0, 1].
        confidence: NTC confidence s_c in (0, 1); NaN on frames where no update was possible
            (target lost or within ``min_update_interval`` of the last NTC run), as the NTC graph
            is only run when its answer can change something.
        template_updated: the dynamic template was replaced from this frame.
        ok: ``score`` is above the lost-target threshold.
        frame_index: 0 for the init frame, then 1, 2, ...
    """

    box: tuple[float, float, float, float]
    score: float
    confidence: float
    template_updated: bool
    ok: bool
    frame_index: int

    def __post_init__(self) -> None:
        if len(self.box) != 4:
            raise ValueError(f"box must have 4 values, got {len(self.box)}")


@dataclass(frozen=True)
class _State:
    template_static: np.ndarray  # (1, T, T, 3) uint8: graph 2 re-encodes it with each candidate
    template_tokens: np.ndarray  # (1, N_t, C) float32: graph 2's encoding of (static, dynamic template)
    box: np.ndarray  # (4,) float64 x, y, w, h
    frame_index: int
    last_check: int  # frame of the last NTC run (or of init)
    frame_shape: tuple[int, int]
    lost_frames: int = 0  # consecutive frames with ok False: how far the search region has widened
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(2))  # centre px/frame, kept when coasting or leading


@dataclass(frozen=True)
class _Look:
    """A frame's search region and how its peak is read."""

    info: CropInfo
    window: np.ndarray | None
    beyond_last_region: bool  # widened or scanned: a peak there must also beat LostSearch.reacquire


@dataclass(frozen=True)
class _Step:
    """Graph 1's answer for one target, decoded; ``ntc_inputs`` when an update check is due this frame."""

    index: int
    ok: bool
    box: np.ndarray
    score: float
    ntc_inputs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None


def as_bgr_frame(frame) -> np.ndarray:
    """Validate a frame and return it as a contiguous (H, W, 3) uint8 BGR array."""
    if not isinstance(frame, np.ndarray):
        raise FrameTypeError(
            f"frame must be a numpy array (H, W, 3) uint8 BGR, got {type(frame).__name__}"
        )
    if frame.dtype != np.uint8:
        raise FrameTypeError(
            f"frame must be uint8, got {frame.dtype}; convert first, e.g. "
            "np.clip(frame * 255, 0, 255).astype(np.uint8) for floats in [0, 1]"
        )
    if frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 1):
        if frame.size == 0:
            raise InvalidFrameError(f"frame is empty: shape {frame.shape}")
        return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_GRAY2BGR)
    if frame.ndim != 3 or frame.shape[2] not in (3, 4):
        raise InvalidFrameError(
            f"frame must have shape (H, W, 3) BGR (or (H, W), (H, W, 1) gray, (H, W, 4) BGRA), got {frame.shape}"
        )
    if frame.shape[0] == 0 or frame.shape[1] == 0:
        raise InvalidFrameError(f"frame is empty: shape {frame.shape}")
    if frame.shape[2] == 4:
        return cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_BGRA2BGR)
    return np.ascontiguousarray(frame)


def as_box(box, frame_shape: tuple[int, int]) -> np.ndarray:
    """Validate an (x, y, w, h) box against a frame of shape (H, W)."""
    if isinstance(box, (str, bytes)) or box is None or not hasattr(box, "__len__"):
        raise BoxTypeError(f"box must be a sequence of 4 numbers (x, y, w, h), got {type(box).__name__}")
    if len(box) != 4:
        raise InvalidBoxError(f"box must have 4 values (x, y, w, h), got {len(box)}")
    try:
        b = np.array([float(v) for v in box], np.float64)
    except (TypeError, ValueError) as exc:
        raise BoxTypeError(f"box values must be numbers, got {list(box)!r}") from exc
    if not np.isfinite(b).all():
        raise InvalidBoxError(f"box values must be finite, got {b.tolist()}")
    if b[2] <= 0 or b[3] <= 0:
        raise InvalidBoxError(f"box width and height must be > 0, got w={b[2]}, h={b[3]}")
    h, w = frame_shape
    if b[0] >= w or b[1] >= h or b[0] + b[2] <= 0 or b[1] + b[3] <= 0:
        raise InvalidBoxError(f"box {b.tolist()} lies entirely outside the {w}x{h} frame")
    return b


def search_region(box, meta: ModelMetadata, widen: float = 1.0) -> CropInfo:
    """The search crop around ``box``: the model's region (factor and floor) times ``widen`` (the
    lost search's growth; 1 = the ordinary region). One rule for the tracker and its diagnostics."""
    return crop_info(box, meta.search_factor * widen, meta.search_size, round(meta.search_min_side * widen))


def template_region(box, meta: ModelMetadata) -> CropInfo:
    """The template crop around ``box`` (the model's template factor, size and floor)."""
    return crop_info(box, meta.template_factor, meta.template_size, meta.template_min_side)


class Tracker:
    """MATrack single-object tracker over onnxruntime (or any :class:`Backend`).

    Args:
        model: path of graph 1, an already loaded :class:`OnnxModel` (to share it between
            trackers), or another backend; ``None`` = the shipped default model, on the engine
            ``matrack-rt calibrate --engines ...`` chose on this machine when no ``ntc_model``,
            ``providers`` or ``intra_op_threads`` is given (else onnxruntime); every such ``Tracker()`` in a
            process shares one loaded onnxruntime model (:func:`matrack_rt.loader.shared_default_model`).
        ntc_model: path of graph 2 when it is not beside graph 1 as ``<name>.ntc.onnx``.
        providers: onnxruntime execution providers (default: the best available, CPU last).
        intra_op_threads: graph-1 onnxruntime threads; None (default) = this machine's calibration
            (``matrack-rt calibrate``), else the model's recommendation (its metadata), else the
            usable physical cores; 0 = all cores.
        hanning: multiply the score map by a Hanning window before taking the peak.
        window_power: the window's power (1: OSTrack's Hanning window; below 1 flatter, 0: none).
            Default: the model's metadata (``matrack_rt.window_power``), else 1.
        motion_lead: while the target is tracked, centre the search region on the last box moved on by
            this many frames of the centre's velocity (an exponential average of its steps, at most one
            side per frame); 0: on the last box (OSTrack). In [0, 2]. Default: the model's metadata
            (``matrack_rt.motion_lead``), else 0.
        scale_penalty: SiamRPN's size-change penalty k (ours for this tracker): the peak is taken on the windowed
            score times exp(-(r * s - 1) * k), r and s the aspect and size change from the last box, so a candidate
            of another size must score higher to win; the score ``ok`` reads is the windowed one. In [0, 1];
            default: the metadata (``matrack_rt.scale_penalty``), else 0 (none, OSTrack).
        size_lr: SiamRPN's size smoothing: the new box's size is the last one's moved towards the peak's by
            ``size_lr`` times the penalty and the score there (the centre is the peak's). In [0, 1]; default: the
            metadata (``matrack_rt.size_lr``), else 0 (none: the peak's own size, OSTrack).
        update_band: NTC band ``(low, high)``; the dynamic template is replaced when
            low <= s_c <= high. Default: the model's metadata (the shipped model: the paper's
            (0.3, 0.8); the configuration default is (0.5, 1.0)).
        min_update_interval: frames between two NTC runs, and so between two template updates
            (>= 1). Counted from the last run, accepted or not: graph 2 also encodes the candidate
            template, so it is not run on every frame while the confidence stays out of the band.
        template_updates: False keeps the first dynamic template for good (the NTC graph never
            runs): the "updates off" arm of an NTC ablation.
        lost_threshold: ``ok`` is False when the score is at or below this (default: the model's
            metadata, else 0.2). While lost, the box stays where it was.
        lost_search: a :class:`LostSearch`: after ``delay`` lost frames the search region grows by
            ``growth`` per lost frame up to ``max_scale`` times its side, so a target that moved on
            is found again (DaSiamRPN's local-to-global search); a peak in a widened region must
            also score above ``reacquire``; after ``scan`` lost frames the widest region visits a
            grid over the frame, one place per frame; with ``coast`` the region of a lost target moves
            on along the box's last velocity for up to that many frames. Default: the model's metadata, else
            ``LostSearch()`` = search only where the target was last seen.
        clip_margin: px of the box kept inside the frame when clipping (OSTrack: 10).
    """

    def __init__(self, model: str | os.PathLike | Backend | None = None, *, ntc_model=None,
                 providers: list[str] | None = None, intra_op_threads: int | None = None, hanning: bool = True,
                 update_band: tuple[float, float] | None = None, min_update_interval: int = 10,
                 lost_threshold: float | None = None, clip_margin: float = 2.0,
                 template_updates: bool = True, lost_search: LostSearch | None = None,
                 window_power: float | None = None, motion_lead: float | None = None,
                 scale_penalty: float | None = None, size_lr: float | None = None) -> None:
        if model is None and ntc_model is None and providers is None and intra_op_threads is None:
            model = shared_default_model()  # the shipped model, one per process; the engine calibrated here
        elif model is None:
            model = default_model_path()
        if isinstance(model, (str, os.PathLike)):
            model = onnx_model(model, ntc_model, providers=providers, intra_op_threads=intra_op_threads)
        elif not all(hasattr(model, a) for a in ("run_graph1", "run_ntc", "metadata")):
            raise ModelFileError(f"model must be a path, an OnnxModel or a backend, got {type(model).__name__}")
        self.model: Backend = model
        meta = model.metadata
        if not isinstance(hanning, bool):
            raise ConfigError(f"hanning must be True or False, got {hanning!r}")
        band = update_band if update_band is not None else (meta.update_low, meta.update_high)
        if (not isinstance(band, (tuple, list)) or len(band) != 2
                or not all(isinstance(v, (int, float)) for v in band) or not 0 <= band[0] < band[1] <= 1):
            raise ConfigError(f"update_band must be (low, high) with 0 <= low < high <= 1, got {band!r}")
        if not isinstance(min_update_interval, int) or min_update_interval < 1:
            raise ConfigError(f"min_update_interval must be an int >= 1, got {min_update_interval!r}")
        if lost_threshold is None:
            lost_threshold = meta.lost_threshold if meta.lost_threshold is not None else DEFAULT_LOST_THRESHOLD
        if not isinstance(lost_threshold, (int, float)) or not 0 <= lost_threshold < 1:
            raise ConfigError(f"lost_threshold must be in [0, 1), got {lost_threshold!r}")
        if lost_search is None:
            lost_search = meta.lost_search if meta.lost_search is not None else LostSearch()
        if not isinstance(lost_search, LostSearch):
            raise ConfigError(f"lost_search must be a LostSearch(growth, max_scale, delay), got {lost_search!r}")
        if not isinstance(template_updates, bool):
            raise ConfigError(f"template_updates must be True or False, got {template_updates!r}")
        if not isinstance(clip_margin, (int, float)) or clip_margin < 0:
            raise ConfigError(f"clip_margin must be >= 0, got {clip_margin!r}")
        self.update_band = (float(band[0]), float(band[1]))
        self.min_update_interval = min_update_interval
        self.template_updates = template_updates
        self.lost_threshold = float(lost_threshold)
        self.lost_search = lost_search
        self.clip_margin = float(clip_margin)
        power = check_runtime_setting("window_power", meta.window_power if window_power is None else window_power)
        self.window = hanning_window(meta.feat_size, power) if hanning else None
        self.motion_lead = check_runtime_setting("motion_lead", meta.motion_lead if motion_lead is None else motion_lead)
        self.scale_penalty = check_runtime_setting("scale_penalty",
                                                   meta.scale_penalty if scale_penalty is None else scale_penalty)
        self.size_lr = check_runtime_setting("size_lr", meta.size_lr if size_lr is None else size_lr)
        self._meta = meta
        self._state: _State | None = None
        self._last: TrackResult | None = None

    # --- public API ------------------------------------------------------------------------------
    def init(self, frame: np.ndarray, box) -> None:
        """Start tracking the object in ``box`` = (x, y, w, h) of ``frame`` (BGR uint8)."""
        img = as_bgr_frame(frame)
        b = as_box(box, img.shape[:2])
        template = self._template(img, b)  # centred on the box as given, even if it leaves the frame
        h, w = img.shape[:2]
        state_box = clip_box(b, w, h, self.clip_margin)
        tokens = encode_templates(self.model, template, template)  # the dynamic template starts as the static one
        self._state = _State(template, tokens, state_box, 0, 0, (h, w))
        self._last = TrackResult(tuple(float(v) for v in state_box), 1.0, math.nan, False, True, 0)

    def track(self, frame: np.ndarray) -> TrackResult:
        """Locate the target in the next frame."""
        img = self._checked_frame(frame)
        look = self._plan()
        out = self.model.run_graph1(self._state.template_tokens, crop(img, look.info)[None])
        step = self._read(img, look, {k: v[0] for k, v in out.items()})
        ntc = self.model.run_ntc(*step.ntc_inputs) if step.ntc_inputs is not None else None
        return self._commit(step, ntc)

    # --- one frame in steps: check, plan the region, read graph 1's answer, commit (MultiTracker batches them) ---
    def _checked_frame(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` as BGR uint8, or an error if it cannot be tracked now (the state is untouched)."""
        st = self._state
        if st is None:
            raise NotInitializedError("track() called before init(frame, box)")
        img = as_bgr_frame(frame)
        if img.shape[:2] != st.frame_shape:
            raise InvalidFrameError(
                f"frame size changed from {st.frame_shape[1]}x{st.frame_shape[0]} to "
                f"{img.shape[1]}x{img.shape[0]}; call init() again for a new resolution"
            )
        return img

    def _plan(self) -> _Look:
        """Where this frame's search region is and how its peak is read, from the state alone."""
        st, m, ls = self._state, self._meta, self.lost_search
        scanning = ls.scan > 0 and st.lost_frames >= ls.scan
        widen = ls.max_scale if scanning else lost_search_scale(st.lost_frames - ls.delay, ls.growth, ls.max_scale)
        if st.lost_frames == 0:
            centre = led_box(st.box, st.velocity, self.motion_lead)
        else:
            centre = coasted_box(st.box, st.velocity, st.lost_frames, ls.coast) if ls.coast else st.box
        info = search_region(centre, m, widen)
        # the window stays on a widened region: measured on dev/ and a synthetic validation set,
        # dropping it there let look-alikes far from the last box win more often
        window = self.window
        if scanning:  # the widest region, moved to the next place of a grid over the frame
            side = m.search_size / info.scale
            centres = scan_centres(st.frame_shape[1], st.frame_shape[0], side)
            cx, cy = centres[(st.lost_frames - ls.scan) % len(centres)]
            info = replace(info, x0=cx - side / 2, y0=cy - side / 2)
            window = None  # no prior on where in a scanned region the target reappears
        return _Look(info, window, scanning or widen > 1.0)

    def _read(self, img: np.ndarray, look: _Look, out: dict[str, np.ndarray]) -> _Step:
        """Graph 1's answer for one target (``out``: its outputs without the batch axis) decoded; the NTC's
        inputs when an update check is due."""
        st, ls = self._state, self.lost_search
        size = out["size_map"]
        last_wh = None
        if self.scale_penalty or self.size_lr:  # SiamRPN's post-processing, against the last box in crop units
            last_wh = st.box[2:] * look.info.scale / self._meta.search_size
        penalty = size_change_penalty(size, last_wh, self.scale_penalty) if self.scale_penalty else None
        box_n, score, raw = decode_peak(out["score_map"][0], size, out["offset_map"], look.window, penalty)
        index = st.frame_index + 1
        ok = score > self.lost_threshold and (not look.beyond_last_region or score > ls.reacquire)
        new_box = st.box
        if ok and self.size_lr:  # the penalty of the peak's own size, times its score (SiamRPN's rate)
            peak_penalty = size_change_penalty(box_n[2:].reshape(2, 1, 1), last_wh, self.scale_penalty)[0, 0]
            new_box = self._frame_box(box_n, look.info, st.box[2:], self.size_lr * float(peak_penalty) * raw)
        elif ok:
            new_box = self._frame_box(box_n, look.info)
        ntc_inputs = None
        if ok and self.template_updates and index - st.last_check >= self.min_update_interval:
            # graph 2 scores the current dynamic template and encodes the candidate in one run
            ntc_inputs = (out["search_tokens"][None], out["dynamic_tokens"][None], st.template_static,
                          self._template(img, new_box))
        return _Step(index, ok, new_box, score, ntc_inputs)

    def _commit(self, step: _Step, ntc: tuple[float, np.ndarray] | None) -> TrackResult:
        """The new state from a read step and, when it ran, graph 2's (confidence, candidate tokens)."""
        st, ls = self._state, self.lost_search
        confidence, updated, last_check, tokens = math.nan, False, st.last_check, st.template_tokens
        if ntc is not None:
            confidence, candidate_tokens = ntc
            low, high = self.update_band
            if low <= confidence <= high:
                tokens, updated = candidate_tokens, True
            last_check = step.index
        velocity = st.velocity
        if step.ok and (ls.coast or self.motion_lead):  # over the frames since the last box found, the lost ones included
            velocity = update_velocity(st.velocity, st.box, step.box, st.lost_frames + 1)
        self._state = replace(st, template_tokens=tokens, box=step.box, frame_index=step.index, last_check=last_check,
                              lost_frames=0 if step.ok else st.lost_frames + 1, velocity=velocity)
        self._last = TrackResult(tuple(float(v) for v in step.box), step.score, confidence, updated, step.ok, step.index)
        return self._last

    def update(self, frame: np.ndarray) -> tuple[bool, tuple[int, int, int, int]]:
        """OpenCV's tracker verb: ``ok, (x, y, w, h) = tracker.update(frame)``.

        As OpenCV's trackers, the box is an integer ``Rect`` (each value rounded), so it goes
        straight into ``cv2.rectangle(image, box, colour)``; ``track()`` keeps the float box.
        """
        r = self.track(frame)
        return r.ok, rect_from_box(r.box)

    def getTrackingScore(self) -> float:  # noqa: N802 - OpenCV's spelling, for drop-in use
        """The last frame's score (as ``cv2.TrackerVit.getTrackingScore``)."""
        if self._last is None:
            raise NotInitializedError("getTrackingScore() called before init(frame, box)")
        return self._last.score

    def reset(self) -> None:
        """Forget the target; ``init`` must be called again."""
        self._state = None
        self._last = None

    @property
    def initialized(self) -> bool:
        return self._state is not None

    @property
    def last_result(self) -> TrackResult | None:
        return self._last

    # --- internals -------------------------------------------------------------------------------
    def _frame_box(self, box_n: np.ndarray, info: CropInfo, last_wh: np.ndarray | None = None,
                   lr: float = 1.0) -> np.ndarray:
        """A crop-normalized peak box as an (x, y, w, h) frame box, clipped to the frame; with ``lr`` < 1 its size is
        ``last_wh`` moved towards the peak's by ``lr`` (SiamRPN's smoothing), about the peak's centre."""
        h, w = self._state.frame_shape
        box = info.to_frame(cxcywh_to_xywh(box_n * self._meta.search_size))
        if lr < 1.0:
            centre = box[:2] + box[2:] / 2
            size = np.asarray(last_wh, np.float64) * (1 - lr) + box[2:] * lr
            box = np.concatenate([centre - size / 2, size])
        return clip_box(box, w, h, self.clip_margin)

    def _template(self, img: np.ndarray, box: np.ndarray) -> np.ndarray:
        return crop(img, template_region(box, self._meta))[None]
