"""Trackers the evaluation runner can build by name, in any worker process.

- ``matrack``: this project's tracker (``model`` = graph-1 path, default the shipped model); with ``companions``
  K > 0 the target is tracked by a :class:`~matrack_rt.MultiTracker` beside K other boxes of its size (how a
  target fares in a batch: dynamic int8 shares one quantization scale over it).
- ``static``: the do-nothing baseline, the first box on every frame.
- ``mil``: OpenCV's ``cv2.TrackerMIL``.
- ``nano``: OpenCV's ``cv2.TrackerNano`` (``model`` = folder with NanoTrack's backbone and head ONNX).
- ``vit``: OpenCV's ``cv2.TrackerVit`` (``model`` = its ONNX file).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, ModelFileError

TRACKER_KINDS = ("matrack", "static", "mil", "nano", "vit")


@dataclass(frozen=True)
class TrackerSpec:
    """Picklable recipe for a tracker: ``kind``, optional ``model`` path, display ``name``, options."""

    kind: str
    model: str | None = None
    name: str | None = None
    threads: int | None = None  # graph-1 threads (None: the model's default)
    engine: str = "onnxruntime"  # matrack only: one of loader.ENGINES
    companions: int = 0  # matrack only: other targets tracked in the same batch (MultiTracker; 0: a Tracker)

    def __post_init__(self) -> None:
        from ..loader import ENGINES

        if self.kind not in TRACKER_KINDS:
            raise ConfigError(f"unknown tracker {self.kind!r}; expected one of {TRACKER_KINDS}")
        if self.engine not in ENGINES:
            raise ConfigError(f"unknown engine {self.engine!r}; expected one of {ENGINES}")
        if self.engine != "onnxruntime" and self.kind != "matrack":
            raise ConfigError(f"--engine applies to the matrack tracker only, not {self.kind!r}")
        if self.companions and (self.kind != "matrack" or self.engine != "onnxruntime"):
            raise ConfigError("--companions applies to the matrack tracker on onnxruntime only")
        if not isinstance(self.companions, int) or self.companions < 0:
            raise ConfigError(f"companions must be an int >= 0, got {self.companions!r}")
        if self.kind in ("nano", "vit") and not self.model:
            raise ConfigError(f"tracker {self.kind!r} needs its model files (--model)")

    @property
    def display_name(self) -> str:
        if self.name:
            return self.name
        if self.kind == "matrack" and self.model:
            return Path(self.model).stem
        return {"matrack": "MATrack-edge", "static": "FirstBox", "mil": "MIL", "nano": "NanoTrackV2",
                "vit": "VitTrack"}[self.kind]

    def build(self):
        if self.kind == "matrack":
            from ..loader import load_model
            from ..tracker import Tracker

            model = load_model(self.engine, self.model, self.threads)
            return CompanionTracker(model, self.companions) if self.companions else Tracker(model)
        if self.kind == "static":
            return FirstBoxTracker()
        return OpenCVTracker(self)


def companion_boxes(box, frame_shape: tuple[int, int], k: int) -> list[np.ndarray]:
    """``k`` boxes of ``box``'s size spread over the frame: two rows (a quarter and three quarters down), evenly
    across, each kept inside the frame. Deterministic, so every tracker meets the same company."""
    h, w = frame_shape
    bw, bh = min(float(box[2]), w - 1.0), min(float(box[3]), h - 1.0)
    out = []
    for i in range(k):
        cx = w * (i // 2 + 0.5) / ((k + 1) // 2)
        cy = h * (0.25 if i % 2 == 0 else 0.75)
        out.append(np.array([min(max(cx - bw / 2, 0.0), w - bw), min(max(cy - bh / 2, 0.0), h - bh), bw, bh]))
    return out


class CompanionTracker:
    """One target tracked by a MultiTracker beside ``companions`` others (:func:`companion_boxes`); answers
    the target's result, as a Tracker would."""

    def __init__(self, model, companions: int) -> None:
        from ..multi import MultiTracker

        self.multi = MultiTracker(model)
        self.companions = companions

    def init(self, frame: np.ndarray, box) -> None:
        for target in self.multi.targets:
            self.multi.remove(target)
        self.target = self.multi.add(frame, box)
        for other in companion_boxes(box, frame.shape[:2], self.companions):
            self.multi.add(frame, other)

    def track(self, frame: np.ndarray):
        return self.multi.track(frame)[self.target]


class FirstBoxTracker:
    """Baseline: answers the initial box on every frame."""

    def init(self, frame: np.ndarray, box) -> None:
        self.box = tuple(float(v) for v in box)

    def track(self, frame: np.ndarray):
        return self.box


class OpenCVTracker:
    """Adapter for OpenCV's trackers (integer boxes in, integer boxes out, as OpenCV answers)."""

    def __init__(self, spec: TrackerSpec) -> None:
        self.spec = spec
        self._make()

    def _make(self) -> None:
        spec = self.spec
        if spec.kind == "mil":
            self.impl = cv2.TrackerMIL_create()
        elif spec.kind == "nano":
            folder = Path(spec.model)
            backbone = sorted(folder.glob("*backbone*.onnx"))
            head = sorted(folder.glob("*head*.onnx"))
            if not backbone or not head:
                raise ModelFileError(f"{folder} must hold NanoTrack's *backbone*.onnx and *head*.onnx")
            params = cv2.TrackerNano_Params()
            params.backbone, params.neckhead = str(backbone[0]), str(head[0])
            self.impl = cv2.TrackerNano_create(params)
        else:
            if not Path(spec.model).is_file():
                raise ModelFileError(f"VitTrack model not found: {spec.model}")
            params = cv2.TrackerVit_Params()
            params.net = str(spec.model)
            self.impl = cv2.TrackerVit_create(params)

    def init(self, frame: np.ndarray, box) -> None:
        self._make()  # OpenCV trackers cannot be re-initialized reliably
        x, y, w, h = (int(round(float(v))) for v in box)
        self.impl.init(frame, (x, y, max(w, 1), max(h, 1)))
        self.box = tuple(float(v) for v in box)

    def track(self, frame: np.ndarray):
        ok, box = self.impl.update(frame)
        if ok:
            self.box = tuple(float(v) for v in box)
        return self.box
