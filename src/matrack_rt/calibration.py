"""The files beside a model that tune how it runs on a machine, read (never measured) here.

- ``X.threads.json``: this machine's calibration (``matrack-rt calibrate``, :mod:`matrack_rt.calibrate`): the
  fastest graph-1 thread count and spin setting for one model id and core count, and, when other engines
  competed, the engine that won.
- ``X.engines.json`` beside the fp32 graph ``X.onnx``: the model's engine checks (``benchmarks/engine_drift.py``),
  the tracking AUC drift of each other engine against onnxruntime fp32. An engine may compete in a calibration
  only if its drift is within :data:`DRIFT_BOUND` points on every set of :data:`CHECK_SETS`.

:func:`matrack_rt.loader.load_model` reads both when the caller names neither an engine nor a thread count.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .graph_io import fp32_graph_of

# An engine's tracking AUC within this many points of onnxruntime fp32 ...
DRIFT_BOUND = 1.0
# ... on each of these sets (dev/ as it is, and the held-out synthetic night set)
CHECK_SETS = ("dev", "synthetic")


def calibration_path(model_path: str | os.PathLike) -> Path:
    p = Path(model_path)
    return p.with_name(p.name[: -len(".onnx")] + ".threads.json" if p.name.endswith(".onnx") else p.name + ".threads.json")


def engine_checks_path(model_path: str | os.PathLike) -> Path:
    """Where the engine checks of ``model_path``'s pair live: ``X.engines.json`` beside ``X.onnx``."""
    fp32 = fp32_graph_of(model_path)
    return fp32.with_name(fp32.name[: -len(".onnx")] + ".engines.json")


def read_engine_checks(model_path: str | os.PathLike, model_id: str) -> dict:
    """``{engine: {set: {"drift": ...}, ...}}`` for this model id, or {} (no file, another model, malformed)."""
    try:
        data = json.loads(engine_checks_path(model_path).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("model_id") != model_id or not isinstance(data.get("engines"), dict):
        return {}
    return data["engines"]


def engine_check_failure(engine: str, check, bound: float = DRIFT_BOUND) -> str | None:
    """Why ``engine`` may not compete (None: it may): its check must give, for every set in
    :data:`CHECK_SETS`, an AUC drift vs onnxruntime fp32 within ``bound`` points."""
    if not isinstance(check, dict):
        return f"no AUC drift check for {engine} (run benchmarks/engine_drift.py)"
    for name in CHECK_SETS:
        drift = check.get(name, {}).get("drift") if isinstance(check.get(name), dict) else None
        if not isinstance(drift, (int, float)) or isinstance(drift, bool):
            return f"the check of {engine} has no {name} drift"
        if abs(drift) > bound:
            return f"{engine} drifts {drift:+.2f} AUC points on {name} (allowed: within {bound:g})"
    return None


def read_calibration(model_path: str | os.PathLike, model_id: str) -> dict | None:
    """The calibration beside ``model_path`` if it fits this model and this machine, else None."""
    path = calibration_path(model_path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("model_id") != model_id or data.get("cpu_count") != os.cpu_count():
        return None
    threads, spin = data.get("intra_op_threads"), data.get("spin")
    if not isinstance(threads, int) or threads < 0 or not isinstance(spin, bool):
        return None
    return data


def calibrated_engine(model_path: str | os.PathLike, model_id: str,
                      engines: tuple[str, ...]) -> tuple[str, int, Path] | None:
    """``(engine, graph-1 threads, graph file)`` when this machine's calibration of ``model_path`` chose an
    engine of ``engines`` other than onnxruntime, else None (no record, onnxruntime won, or a malformed record)."""
    record = read_calibration(model_path, model_id)
    if record is None or record.get("engine", "onnxruntime") == "onnxruntime":
        return None
    engine, threads, name = record.get("engine"), record.get("engine_threads"), record.get("engine_model")
    if (engine not in engines or not isinstance(threads, int) or isinstance(threads, bool) or threads < 1
            or not isinstance(name, str) or Path(name).name != name):
        return None
    return engine, threads, Path(model_path).with_name(name)
