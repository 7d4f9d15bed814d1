"""Many targets in one video: ``MultiTracker.add(frame, box) -> id``, then ``track(frame) -> {id: TrackResult}``.

Each target keeps its own state exactly as a :class:`~matrack_rt.Tracker` would (templates, NTC updates, lost
search, motion lead: it *is* a ``Tracker`` driven step by step), but graph 1 runs once per frame for all the
targets, on one batch of crops cut into a preallocated buffer, and graph 2 once for the targets due an NTC check.
That needs graphs with a batch axis (``matrack_rt.batch`` = ``dynamic`` in their metadata, ``export_onnx.py
--batch dynamic``; the shipped files have one). With the fp32 graphs a target's boxes are a lone ``Tracker``'s;
dynamic int8 takes one quantization scale over the whole batch, so int8 boxes drift a little with the company a
target keeps (measured in the README, "Many targets").
"""

from __future__ import annotations

import os

import numpy as np

from .errors import ConfigError, InvalidFrameError, NotInitializedError, UnknownTargetError
from .geometry import crop
from .loader import default_model_path, onnx_model
from .tracker import Tracker, TrackResult, as_bgr_frame


class MultiTracker:
    """Several targets, one batched graph-1 call per frame.

    Args:
        model: graph 1's path, a loaded model (shared with other trackers freely) or ``None`` for the shipped
            model's batch-axis export (``models/matrack_edge_batch.int8.onnx``); its graphs must have a batch axis.
        **options: ``Tracker``'s keyword options (``lost_threshold``, ``lost_search``, ``motion_lead``, ...), the
            same for every target, checked here once.

    Not thread-safe, as ``Tracker``. A frame must have the size of the frames the targets were added on.
    """

    def __init__(self, model=None, **options) -> None:
        if model is None:
            model = onnx_model(default_model_path(batched=True))
        elif isinstance(model, (str, os.PathLike)):
            model = onnx_model(model)
        if getattr(getattr(model, "metadata", None), "batch", "1") != "dynamic":
            raise ConfigError(f"MultiTracker needs graphs with a batch axis (metadata matrack_rt.batch = dynamic), "
                              f"and {getattr(model, 'path', model)} has a fixed batch of 1: re-export it with "
                              "export/export_onnx.py --batch dynamic")
        Tracker(model, **options)  # every option checked before any target exists
        self.model = model
        self._options = options
        self._trackers: dict[int, Tracker] = {}
        self._next_id = 1
        self._frame_shape: tuple[int, int] | None = None
        m = model.metadata
        rows, channels = m.token_shapes["template_tokens"][1:]
        self._crops = np.zeros((0, m.search_size, m.search_size, 3), np.uint8)
        self._tokens = np.zeros((0, rows, channels), np.float32)
        self._in_slot: list[object] = []  # the token array each slot of self._tokens holds a copy of

    @property
    def targets(self) -> tuple[int, ...]:
        """The ids tracked now, in the order they were added."""
        return tuple(self._trackers)

    def __len__(self) -> int:
        return len(self._trackers)

    @property
    def last_results(self) -> dict[int, TrackResult]:
        """Each target's latest result (after ``add``: its init box, score 1)."""
        return {i: t.last_result for i, t in self._trackers.items()}

    def add(self, frame: np.ndarray, box) -> int:
        """Start tracking the object in ``box`` (x, y, w, h) of ``frame``; returns its id (1, 2, ... never reused).
        A bad frame or box is refused with the tracker's error, and the other targets are untouched."""
        img = as_bgr_frame(frame)
        if self._trackers and img.shape[:2] != self._frame_shape:
            raise InvalidFrameError(f"frame is {img.shape[1]}x{img.shape[0]}, but the tracked targets were added on "
                                    f"{self._frame_shape[1]}x{self._frame_shape[0]} frames; remove them first")
        tracker = Tracker(self.model, **self._options)
        tracker.init(img, box)
        target_id, self._next_id = self._next_id, self._next_id + 1
        self._trackers[target_id] = tracker
        self._frame_shape = img.shape[:2]
        self._in_slot = []  # slots follow the targets' order: refill them all on the next frame
        return target_id

    def remove(self, target_id: int) -> None:
        """Stop tracking ``target_id``; the other targets go on as they were."""
        if target_id not in self._trackers:
            raise UnknownTargetError(f"no target {target_id!r}; tracked now: {list(self._trackers)}")
        del self._trackers[target_id]
        self._in_slot = []
        if not self._trackers:
            self._frame_shape = None

    def track(self, frame: np.ndarray) -> dict[int, TrackResult]:
        """Every target in the next frame: ``{id: TrackResult}``. A frame that cannot be tracked is refused before
        any target's state changes."""
        if not self._trackers:
            raise NotInitializedError("track() with no targets: add(frame, box) first")
        ids, trackers = list(self._trackers), list(self._trackers.values())
        img = trackers[0]._checked_frame(frame)  # every target was added on frames of this size
        n = len(trackers)
        crops, tokens = self._buffers(n)
        looks = [t._plan() for t in trackers]
        for k, (t, look) in enumerate(zip(trackers, looks)):
            crop(img, look.info, out=crops[k])
            state_tokens = t._state.template_tokens
            if k >= len(self._in_slot) or self._in_slot[k] is not state_tokens:  # copied only when it changed
                tokens[k] = state_tokens[0]
                self._in_slot[k:k + 1] = [state_tokens]
        out = self.model.run_graph1(tokens, crops)
        steps = [t._read(img, look, {name: value[k] for name, value in out.items()})
                 for k, (t, look) in enumerate(zip(trackers, looks))]
        due = [k for k, s in enumerate(steps) if s.ntc_inputs is not None]
        ntc: dict[int, tuple[float, np.ndarray]] = {}
        if due:
            inputs = [np.concatenate([steps[k].ntc_inputs[j] for k in due]) for j in range(4)]
            confidences, candidates = self.model.run_ntc_batch(*inputs)
            ntc = {k: (float(confidences[i]), candidates[i:i + 1]) for i, k in enumerate(due)}
        return {i: t._commit(s, ntc.get(k)) for k, (i, t, s) in enumerate(zip(ids, trackers, steps))}

    def _buffers(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The first ``n`` rows of the crop and token batches, grown (doubled) when more targets than ever are tracked."""
        if len(self._crops) < n:
            size = max(n, 2 * len(self._crops))
            self._crops = np.zeros((size, *self._crops.shape[1:]), np.uint8)
            self._tokens = np.zeros((size, *self._tokens.shape[1:]), np.float32)
            self._in_slot = []
        return self._crops[:n], self._tokens[:n]
