"""Where a model is loaded: path -> engine -> threads -> backend, decided in one place.

:func:`load_model` is what ``Tracker()``, ``matrack-rt track`` and the benchmarks call. With no engine and no
thread count named, this machine's calibration (:mod:`matrack_rt.calibration`, written by ``matrack-rt
calibrate``) decides both; without one, onnxruntime runs with the model's recommended thread count.

Layers, each importing only those below it: ``graph_io`` / ``config`` / ``errors`` -> ``session``
(onnxruntime) and ``calibration`` (reading the files beside a model) -> ``backends`` (OpenCV DNN, OpenVINO)
-> ``loader`` -> ``tracker`` -> ``calibrate`` (measuring) and ``cli``.
"""

from __future__ import annotations

import os
import threading
import warnings
from importlib import resources
from pathlib import Path

from .backends import OpenCVDnnBackend, OpenVINOBackend
from .calibration import calibrated_engine, calibration_path, read_calibration
from .errors import ConfigError, ModelFileError
from .graph_io import fp32_graph_of
from .session import OnnxModel, read_metadata

# The int8 variant (dynamic int8 MatMuls): within a fraction of an AUC point of the fp32 graph and the
# fastest variant on CPUs (models/MODEL_CARD.md).
DEFAULT_MODEL_FILE = "matrack_edge.int8.onnx"
# The same weights exported with a batch axis, for MultiTracker (the batch-1 files run ~5-30% faster at batch 1)
DEFAULT_BATCHED_MODEL_FILE = "matrack_edge_batch.int8.onnx"
BACKENDS = ("onnxruntime", "openvino", "opencv")
# what `--engine` names on the command line: OpenVINO with its precision spelled out, never its default
ENGINES = ("onnxruntime", "openvino-f32", "openvino-bf16", "opencv")


def default_model_path(batched: bool = False) -> Path:
    """The shipped model (``batched``: its batch-axis export, for MultiTracker): inside the installed wheel
    (``matrack_rt/_models``), or the source tree's ``models/`` folder for an editable install."""
    name = DEFAULT_BATCHED_MODEL_FILE if batched else DEFAULT_MODEL_FILE
    candidates = [
        Path(str(resources.files("matrack_rt"))) / "_models" / name,
        Path(__file__).resolve().parents[2] / "models" / name,
    ]
    for path in candidates:
        if path.is_file():
            return path
    raise ModelFileError(
        f"the default model {name} was not found (looked in "
        f"{', '.join(str(c.parent) for c in candidates)}); pass a model path"
    )


def _model_id_if_calibrated(path) -> str | None:
    """The model id of ``path`` when a calibration file lies beside it (reading the id builds a session, so a
    model without one is not opened twice just to find that out), else None."""
    if not isinstance(path, (str, os.PathLike)) or not Path(path).is_file() or not calibration_path(path).is_file():
        return None
    return read_metadata(path).get("matrack_rt.model_id", "")


def onnx_model(path, ntc_path=None, *, providers: list[str] | None = None, intra_op_threads: int | None = None,
               spin: bool | None = None) -> OnnxModel:
    """Both graphs in onnxruntime. ``intra_op_threads=None``: this machine's calibration of ``path`` (for its
    model id and core count) when there is one, else the model's recommendation (``OnnxModel``'s default);
    ``spin=None``: the calibration's choice, else spin. ``model.calibrated`` says whether the calibration decided."""
    model_id = _model_id_if_calibrated(path) if intra_op_threads is None else None
    calib = read_calibration(path, model_id) if model_id is not None else None
    if calib is None:
        return OnnxModel(path, ntc_path, providers=providers, intra_op_threads=intra_op_threads, spin=spin)
    model = OnnxModel(path, ntc_path, providers=providers, intra_op_threads=calib["intra_op_threads"],
                      spin=calib["spin"] if spin is None else spin)
    model.calibrated = True
    return model


def make_backend(kind: str, path, **options):
    """``onnxruntime`` (:class:`~matrack_rt.OnnxModel`), ``openvino`` or ``opencv`` by name."""
    if kind == "onnxruntime":
        return onnx_model(path, intra_op_threads=options.pop("threads", None), **options)
    if kind == "openvino":
        return OpenVINOBackend(path, **options)
    if kind == "opencv":
        return OpenCVDnnBackend(path, **options)
    raise ConfigError(f"unknown backend {kind!r}; expected one of {BACKENDS}")


def load_model(engine: str | None = None, model=None, threads: int | None = None):
    """The graph pair of ``model`` on ``engine`` (one of :data:`ENGINES`), ready for ``Tracker(...)``.

    With no ``model``, onnxruntime loads the shipped default (the dynamic-int8 graph, an onnxruntime
    recipe) and the other engines the shipped fp32 graph. ``threads``: graph-1 threads (onnxruntime:
    None = the calibration, else the model's default; OpenVINO: None = 1; OpenCV: its own pool).

    ``engine=None``: the engine this machine's calibration chose for ``model`` (``matrack-rt calibrate
    --engines ...``), else onnxruntime. A calibrated engine that cannot load here (say OpenVINO was
    uninstalled since) is reported with a warning and onnxruntime runs instead."""
    if engine is not None and engine not in ENGINES:
        raise ConfigError(f"unknown engine {engine!r}; expected one of {ENGINES}")
    if model is None:
        default = default_model_path()
        model = default if engine in (None, "onnxruntime") else fp32_graph_of(default)
    if engine is None:
        model_id = _model_id_if_calibrated(model)
        choice = calibrated_engine(model, model_id, ENGINES) if model_id is not None else None
        if choice is None:
            return onnx_model(model, intra_op_threads=threads)
        name, calibrated_threads, graph = choice
        try:
            return load_model(name, graph, threads or calibrated_threads)
        except ModelFileError as exc:
            warnings.warn(f"{calibration_path(model)} chose {name}, which cannot run here ({exc}); "
                          "running onnxruntime instead", RuntimeWarning, stacklevel=2)
            return onnx_model(model, intra_op_threads=threads)
    if engine == "onnxruntime":
        return onnx_model(model, intra_op_threads=threads)
    if engine == "opencv":
        return OpenCVDnnBackend(model, threads=threads)
    return OpenVINOBackend(model, precision=engine.removeprefix("openvino-"), threads=threads or 1)


_SHARED: dict[tuple, object] = {}
_SHARED_LOCK = threading.Lock()


def shared_default_model():
    """``load_model()`` once per process: what ``Tracker()`` with no arguments runs on.

    Every ``Tracker()`` in a process then shares one pair of onnxruntime sessions (thread-safe, read-only) instead
    of each loading its own, whose spinning thread pools would contend for the same cores (eight ``Tracker()`` that
    each loaded the model tracked at about a seventh of the rate of eight sharing one). Engines whose backends are not
    thread-safe (OpenVINO's infer requests, OpenCV DNN) get a fresh backend per tracker, as before. A new
    calibration of the default model (its file changed) is picked up by the next call."""
    path = default_model_path()
    calib = calibration_path(path)
    key = (str(path), calib.stat().st_mtime_ns if calib.is_file() else None)
    with _SHARED_LOCK:
        model = _SHARED.get(key)
        if model is None:
            model = load_model()
            if not isinstance(model, OnnxModel):
                return model
            _SHARED.clear()
            _SHARED[key] = model
        return model
