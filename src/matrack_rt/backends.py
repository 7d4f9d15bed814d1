"""Other engines for the same two ``.onnx`` graphs, behind the tracker's ``Backend`` protocol.

- :class:`OpenCVDnnBackend`: ``cv2.dnn`` (OpenCV is already a runtime dependency).
- :class:`OpenVINOBackend`: OpenVINO's CPU plugin (``pip install 'matrack-rt[openvino]'``). Its
  precision is always explicit: ``precision="f32"`` (default, matches onnxruntime to ~1e-6) or
  ``"bf16"`` (faster on CPUs with AMX/AVX-512 BF16, but not exact: judge it by AUC drift). OpenVINO's
  own default on such CPUs is bf16, which is never used silently here.

Both read and check the graphs' metadata exactly as :class:`~matrack_rt.OnnxModel` does (the pair
must share one model id), so a ``Tracker`` runs unchanged on any of them:
``Tracker(OpenVINOBackend("models/matrack_edge.onnx"))``. :func:`matrack_rt.loader.load_model` picks one
by engine name.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, ModelFileError, ModelMismatchError
from .graph_io import (
    GRAPH1_INPUTS, GRAPH1_OUTPUTS, GRAPH2_INPUTS, GRAPH2_OUTPUTS, ROLE_BACKBONE, ROLE_NTC, find_ntc_path,
)
from .session import ModelMetadata, read_metadata

def _pair_metadata(path: Path, ntc_path: Path) -> ModelMetadata:
    for p in (path, ntc_path):
        if not p.is_file():
            raise ModelFileError(f"model file not found: {p}")
    meta = ModelMetadata.from_props(read_metadata(path), str(path))
    meta2 = ModelMetadata.from_props(read_metadata(ntc_path), str(ntc_path))
    if meta.role != ROLE_BACKBONE or meta2.role != ROLE_NTC:
        raise ModelMismatchError(f"graph roles are {meta.role!r} and {meta2.role!r}; expected "
                                 f"{ROLE_BACKBONE!r} ({path.name}) and {ROLE_NTC!r} ({ntc_path.name})")
    if meta.model_id != meta2.model_id:
        raise ModelMismatchError(f"graphs do not belong together: {path.name} has model id {meta.model_id}, "
                                 f"{ntc_path.name} has {meta2.model_id}")
    return meta


def _paths(path, ntc_path) -> tuple[Path, Path]:
    if not isinstance(path, (str, os.PathLike)):
        raise ModelFileError(f"model must be a path to an .onnx file, got {type(path).__name__}")
    p = Path(path)
    return p, Path(ntc_path) if ntc_path is not None else find_ntc_path(p)


class OpenCVDnnBackend:
    """Both graphs in ``cv2.dnn`` (CPU target). Not thread-safe: one instance per thread."""

    name = "opencv"

    def __init__(self, path, ntc_path=None, threads: int | None = None) -> None:
        self.path, self.ntc_path = _paths(path, ntc_path)
        self.metadata = _pair_metadata(self.path, self.ntc_path)
        try:
            self._g1 = cv2.dnn.readNetFromONNX(str(self.path))
            self._g2 = cv2.dnn.readNetFromONNX(str(self.ntc_path))
        except cv2.error as exc:
            raise ModelFileError(f"OpenCV DNN cannot load {self.path.name}: {exc}") from exc
        if threads:
            cv2.setNumThreads(threads)  # OpenCV's pool is process-wide
        self.precision = "f32"
        self.threads = threads  # None: OpenCV's own pool

    def run_graph1(self, template_tokens, search) -> dict[str, np.ndarray]:
        for name, value in zip(GRAPH1_INPUTS, (template_tokens, search)):
            self._g1.setInput(np.ascontiguousarray(value), name)
        return dict(zip(GRAPH1_OUTPUTS, self._g1.forward(list(GRAPH1_OUTPUTS))))

    def run_ntc(self, search_tokens, dynamic_tokens, template_static, template_dynamic) -> tuple[float, np.ndarray]:
        for name, value in zip(GRAPH2_INPUTS, (search_tokens, dynamic_tokens, template_static, template_dynamic)):
            self._g2.setInput(np.ascontiguousarray(value), name)
        conf, tokens = self._g2.forward(list(GRAPH2_OUTPUTS))
        return float(conf.reshape(-1)[0]), tokens


class OpenVINOBackend:
    """Both graphs compiled by OpenVINO for its CPU plugin, at an explicit precision."""

    name = "openvino"
    PRECISIONS = ("f32", "bf16")

    def __init__(self, path, ntc_path=None, precision: str = "f32", threads: int | None = 1,
                 device: str = "CPU") -> None:
        if precision not in self.PRECISIONS:
            raise ConfigError(f"precision must be one of {self.PRECISIONS} (explicit, never OpenVINO's "
                              f"hardware default), got {precision!r}")
        try:
            import openvino as ov
        except ImportError as exc:
            raise ModelFileError("the OpenVINO backend needs openvino: pip install 'matrack-rt[openvino]'") from exc
        self.path, self.ntc_path = _paths(path, ntc_path)
        self.metadata = _pair_metadata(self.path, self.ntc_path)
        self.precision = precision
        self.threads = threads
        config = {"INFERENCE_PRECISION_HINT": precision}
        if threads:
            config["INFERENCE_NUM_THREADS"] = int(threads)
        core = ov.Core()
        try:
            self._g1 = core.compile_model(str(self.path), device, config)
            self._g2 = core.compile_model(str(self.ntc_path), device, {**config, "INFERENCE_NUM_THREADS": 1})
        except RuntimeError as exc:
            raise ModelFileError(f"OpenVINO cannot compile {self.path.name}: {exc}") from exc
        ran = _precision_name(self._g1.get_property("INFERENCE_PRECISION_HINT"))
        if ran != precision:
            # OpenVINO takes the hint as a wish: on a CPU without native bf16 (no AMX/AVX512-BF16, e.g. an
            # AVX2-only EPYC) it compiles f32, and an engine check read there would be labelled bf16 wrongly
            raise ConfigError(f"OpenVINO compiles {self.path.name} as {ran}, not {precision}, on this CPU "
                              f"(its CPU plugin lists {core.get_property(device, 'OPTIMIZATION_CAPABILITIES')}); "
                              f"use openvino-{ran}")
        self._req1, self._req2 = self._g1.create_infer_request(), self._g2.create_infer_request()
        self._out1 = [self._g1.output(n) for n in GRAPH1_OUTPUTS]
        self._out2 = [self._g2.output(n) for n in GRAPH2_OUTPUTS]

    def run_graph1(self, template_tokens, search) -> dict[str, np.ndarray]:
        res = self._req1.infer({"template_tokens": template_tokens, "search": search})
        # copies: the request's buffers are reused by the next inference
        return {n: np.array(res[o]) for n, o in zip(GRAPH1_OUTPUTS, self._out1)}

    def run_ntc(self, search_tokens, dynamic_tokens, template_static, template_dynamic) -> tuple[float, np.ndarray]:
        res = self._req2.infer(dict(zip(GRAPH2_INPUTS, (search_tokens, dynamic_tokens, template_static,
                                                        template_dynamic))))
        conf, tokens = (res[o] for o in self._out2)
        return float(np.asarray(conf).reshape(-1)[0]), np.array(tokens)


def _precision_name(element_type) -> str:
    """OpenVINO's element type as this module spells precisions (``<Type: 'float32'>`` -> ``f32``)."""
    name = str(getattr(element_type, "get_type_name", lambda: element_type)())
    return {"f32": "f32", "float32": "f32", "bf16": "bf16", "bfloat16": "bf16"}.get(name, name)


def engine_label(backend) -> str:
    """What runs the graphs, precision and graph-1 threads spelled out: ``openvino bf16, 1 thread``."""
    name = getattr(backend, "name", None) or ("onnxruntime" if hasattr(backend, "intra_op_threads") else
                                              type(backend).__name__)
    precision = getattr(backend, "precision", None) or getattr(getattr(backend, "metadata", None), "precision", "?")
    threads = getattr(backend, "intra_op_threads", None) or getattr(backend, "threads", None)
    return f"{name} {precision}" + (f", {threads} thread{'s' if threads != 1 else ''}" if threads else "")
