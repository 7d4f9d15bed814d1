"""One-time calibration: measure the tracker on this machine, remember the fastest setting.

``matrack-rt calibrate MODEL.onnx`` tracks a synthetic night clip with graph 1 on 1, 2, ... threads
(up to the core count, at most 4) with idle threads spinning or sleeping, and writes the fastest
setting to ``MODEL.threads.json`` beside the model (or ``--out``). :class:`~matrack_rt.OnnxModel`
reads that file when the caller chose no thread count, provided it was measured for the same model
id on a machine with the same number of cores; otherwise the model's metadata or its size decides
(:func:`matrack_rt.session.default_intra_op_threads`).

``--engines openvino-bf16,...`` lets other engines compete too (the fp32 graph beside the model, 1 to
4 threads each). An engine may compete only if the model's engine checks (``<fp32 name>.engines.json``
beside the fp32 graph, written by ``benchmarks/engine_drift.py``) show its tracking AUC within
``DRIFT_BOUND`` points of onnxruntime fp32 on every checked set: the user names the engines, the
checks bound the accuracy they cost, and the record names the engine and precision that won, so no
precision is ever picked silently. ``Tracker()`` and ``matrack-rt track`` then run that engine when
the caller names neither an engine nor a thread count (:func:`matrack_rt.backends.engine_model`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .errors import ConfigError, ModelFileError

# Issue 10's bound: an engine's tracking AUC within this many points of onnxruntime fp32 ...
DRIFT_BOUND = 1.0
# ... on each of these sets (dev/ as it is, and the held-out synthetic night set)
CHECK_SETS = ("dev", "synthetic")
# graph-1 variants beside the fp32 graph X.onnx, as export/quantize.py names them
_VARIANT_SUFFIXES = (".int8", ".int8h", ".int8s", ".fp16")


def calibration_path(model_path: str | os.PathLike) -> Path:
    p = Path(model_path)
    return p.with_name(p.name[: -len(".onnx")] + ".threads.json" if p.name.endswith(".onnx") else p.name + ".threads.json")


def fp32_graph_of(model_path: str | os.PathLike) -> Path:
    """The fp32 graph of a variant file: ``X.int8.onnx`` -> ``X.onnx`` (an fp32 path is returned as is)."""
    p = Path(model_path)
    for suffix in _VARIANT_SUFFIXES:
        if p.name.endswith(suffix + ".onnx"):
            return p.with_name(p.name[: -len(suffix + ".onnx")] + ".onnx")
    return p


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


def calibrated_engine(model_path: str | os.PathLike, model_id: str) -> tuple[str, int, Path] | None:
    """``(engine, graph-1 threads, graph file)`` when this machine's calibration of ``model_path``
    chose an engine other than onnxruntime (``calibrate(..., engines=...)``), else None."""
    from .backends import ENGINES

    record = read_calibration(model_path, model_id)
    if record is None or record.get("engine", "onnxruntime") == "onnxruntime":
        return None
    engine, threads, name = record.get("engine"), record.get("engine_threads"), record.get("engine_model")
    if (engine not in ENGINES or not isinstance(threads, int) or isinstance(threads, bool) or threads < 1
            or not isinstance(name, str) or Path(name).name != name):
        return None
    return engine, threads, Path(model_path).with_name(name)


def _tracked_fps(backend, seq, frames: int) -> float:
    from .tracker import Tracker

    tracker = Tracker(backend)
    tracker.init(seq.frames[0], seq.boxes[0])
    for f in seq.frames[1:11]:  # warm-up
        tracker.track(f)
    t0, n = time.perf_counter(), 0
    while n < frames:
        for f in seq.frames[1:]:
            tracker.track(f)
            n += 1
            if n == frames:
                break
    return n / (time.perf_counter() - t0)


def calibrate(model_path: str | os.PathLike, frames: int = 150, out: str | os.PathLike | None = None,
              engines: tuple[str, ...] | list[str] = ()) -> dict:
    """Measure every candidate setting end to end and write the fastest; returns the record.

    onnxruntime's thread settings are always measured; ``engines`` (of
    :data:`matrack_rt.backends.ENGINES`) also compete on the fp32 graph, each only if the model's
    engine checks allow it (:func:`engine_check_failure`). Refused before anything is measured."""
    from .backends import ENGINES, engine_model
    from .session import OnnxModel, read_metadata
    from .synth import EVAL_SEED_BASE, SceneConfig, make_sequence

    extra = [e for e in dict.fromkeys(engines) if e != "onnxruntime"]
    unknown = [e for e in extra if e not in ENGINES]
    if unknown:
        raise ConfigError(f"unknown engine(s) {unknown}; expected some of {list(ENGINES)}")
    fp32 = fp32_graph_of(model_path)
    if extra:
        model_id = read_metadata(model_path).get("matrack_rt.model_id", "")
        checks = read_engine_checks(model_path, model_id)
        for engine in extra:
            why = engine_check_failure(engine, checks.get(engine))
            if why:
                raise ConfigError(f"{engine} may not compete for {Path(model_path).name}: {why} "
                                  f"(checks file: {engine_checks_path(model_path)})")
    seq = make_sequence(EVAL_SEED_BASE + 11, min(frames, 200) + 1, SceneConfig(backgrounds="procedural"))
    n_threads = range(1, min(os.cpu_count() or 1, 4) + 1)
    candidates = [(t, s) for t in n_threads for s in (True, False)]
    fps: dict[str, float] = {}
    model_id = None
    for threads, spin in candidates:
        model = OnnxModel(model_path, providers=["CPUExecutionProvider"], intra_op_threads=threads, spin=spin)
        model_id = model.metadata.model_id
        fps[f"{threads}{'' if spin else '-nospin'}"] = _tracked_fps(model, seq, frames)
    best = max(candidates, key=lambda c: fps[f"{c[0]}{'' if c[1] else '-nospin'}"])
    engine_fps = {(e, t): _tracked_fps(engine_model(e, fp32, t), seq, frames) for e in extra for t in n_threads}
    record = {"model_id": model_id, "cpu_count": os.cpu_count(), "intra_op_threads": best[0], "spin": best[1],
              "engine": "onnxruntime", "frames": frames,
              "fps": {k: round(v, 1) for k, v in fps.items()}
                     | {f"{e}@{t}": round(v, 1) for (e, t), v in engine_fps.items()}}
    if engine_fps:
        (engine, threads), fastest = max(engine_fps.items(), key=lambda kv: kv[1])
        if fastest > max(fps.values()):
            record.update(engine=engine, engine_threads=threads, engine_model=fp32.name)
    dst = Path(out) if out else calibration_path(model_path)
    try:
        tmp = dst.with_name(dst.name + ".tmp")
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        tmp.replace(dst)
    except OSError as exc:
        raise ModelFileError(f"cannot write the calibration to {dst}: {exc.strerror or exc} (use --out)") from exc
    record["path"] = str(dst)
    return record
