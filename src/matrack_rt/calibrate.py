"""One-time thread calibration: measure the tracker on this machine, remember the fastest setting.

``matrack-rt calibrate MODEL.onnx`` tracks a synthetic night clip with graph 1 on 1, 2, ... threads
(up to the core count, at most 4) with idle threads spinning or sleeping, and writes the fastest
setting to ``MODEL.threads.json`` beside the model (or ``--out``). :class:`~matrack_rt.OnnxModel`
reads that file when the caller chose no thread count, provided it was measured for the same model
id on a machine with the same number of cores; otherwise the model's metadata or its size decides
(:func:`matrack_rt.session.default_intra_op_threads`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from .errors import ModelFileError


def calibration_path(model_path: str | os.PathLike) -> Path:
    p = Path(model_path)
    return p.with_name(p.name[: -len(".onnx")] + ".threads.json" if p.name.endswith(".onnx") else p.name + ".threads.json")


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


def calibrate(model_path: str | os.PathLike, frames: int = 150, out: str | os.PathLike | None = None) -> dict:
    """Measure every candidate setting end to end and write the fastest; returns the record."""
    from .session import OnnxModel
    from .synth import EVAL_SEED_BASE, SceneConfig, make_sequence
    from .tracker import Tracker

    seq = make_sequence(EVAL_SEED_BASE + 11, min(frames, 200) + 1, SceneConfig(backgrounds="procedural"))
    candidates = [(t, s) for t in range(1, min(os.cpu_count() or 1, 4) + 1) for s in (True, False)]
    fps: dict[str, float] = {}
    model_id = None
    for threads, spin in candidates:
        model = OnnxModel(model_path, providers=["CPUExecutionProvider"], intra_op_threads=threads, spin=spin)
        model_id = model.metadata.model_id
        tracker = Tracker(model)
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
        fps[f"{threads}{'' if spin else '-nospin'}"] = n / (time.perf_counter() - t0)
    best = max(candidates, key=lambda c: fps[f"{c[0]}{'' if c[1] else '-nospin'}"])
    record = {"model_id": model_id, "cpu_count": os.cpu_count(), "intra_op_threads": best[0], "spin": best[1],
              "frames": frames, "fps": {k: round(v, 1) for k, v in fps.items()}}
    dst = Path(out) if out else calibration_path(model_path)
    try:
        tmp = dst.with_name(dst.name + ".tmp")
        tmp.write_text(json.dumps(record, indent=2) + "\n")
        tmp.replace(dst)
    except OSError as exc:
        raise ModelFileError(f"cannot write the calibration to {dst}: {exc.strerror or exc} (use --out)") from exc
    record["path"] = str(dst)
    return record
