"""One-time calibration: measure the tracker on this machine, remember the fastest setting.

``matrack-rt calibrate MODEL.onnx`` tracks a synthetic night clip with graph 1 on 1, 2, ... threads
(up to the core count, at most 4) with idle threads spinning or sleeping, and writes the fastest
setting to ``MODEL.threads.json`` beside the model (or ``--out``). :func:`matrack_rt.loader.load_model`
(and so ``Tracker``) reads that file (:mod:`matrack_rt.calibration`) when the caller chose no thread
count, provided it was measured for the same model id on a machine with the same number of cores;
otherwise the model's metadata or its size decides (:func:`matrack_rt.session.default_intra_op_threads`).

``--engines openvino-bf16,...`` lets other engines compete too (the fp32 graph beside the model, 1 to
4 threads each). An engine may compete only if the model's engine checks (``<fp32 name>.engines.json``
beside the fp32 graph, written by ``benchmarks/engine_drift.py``) show its tracking AUC within
``DRIFT_BOUND`` points of onnxruntime fp32 on every checked set: the user names the engines, the
checks bound the accuracy they cost, and the record names the engine and precision that won, so no
precision is ever picked silently. ``Tracker()`` and ``matrack-rt track`` then run that engine when
the caller names neither an engine nor a thread count (:func:`matrack_rt.loader.load_model`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .calibration import calibration_path, engine_check_failure, engine_checks_path, read_engine_checks
from .errors import ConfigError, ModelFileError
from .graph_io import fp32_graph_of
from .loader import ENGINES, load_model
from .session import OnnxModel, read_metadata
from .synth import EVAL_SEED_BASE, SceneConfig, make_sequence
from .tracker import Tracker


def _tracked_fps(backend, seq, frames: int) -> float:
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
    :data:`matrack_rt.loader.ENGINES`) also compete on the fp32 graph, each only if the model's
    engine checks allow it (:func:`engine_check_failure`). Refused before anything is measured."""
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
    engine_fps = {(e, t): _tracked_fps(load_model(e, fp32, t), seq, frames) for e in extra for t in n_threads}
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
