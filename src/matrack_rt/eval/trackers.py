"""Trackers the evaluation runner can build by name, in any worker process.

- ``matrack``: this project's tracker (``model`` = graph-1 path, default the shipped model).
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
    engine: str = "onnxruntime"  # matrack only: one of backends.ENGINES

    def __post_init__(self) -> None:
        from ..loader import ENGINES

        if self.kind not in TRACKER_KINDS:
            raise ConfigError(f"unknown tracker {self.kind!r}; expected one of {TRACKER_KINDS}")
        if self.engine not in ENGINES:
            raise ConfigError(f"unknown engine {self.engine!r}; expected one of {ENGINES}")
        if self.engine != "onnxruntime" and self.kind != "matrack":
            raise ConfigError(f"--engine applies to the matrack tracker only, not {self.kind!r}")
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

            return Tracker(load_model(self.engine, self.model, self.threads))
        if self.kind == "static":
            return FirstBoxTracker()
        return OpenCVTracker(self)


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
