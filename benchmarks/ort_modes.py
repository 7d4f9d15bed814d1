#!/usr/bin/env python
"""Graph 1 alone under onnxruntime session settings, in interleaved rounds: why 2 threads gain
less than 2x, and what the session options buy before they go into the runtime.

    python benchmarks/ort_modes.py MODEL.onnx [--rounds 25] [--runs 30] [--json OUT.json]

Settings: sequential execution at 1 and 2 intra-op threads, 2 threads with onnxruntime's
``session.dynamic_block_base`` (finer work splitting: 2, 4, 8), and parallel execution (inter-op
threads run independent branches at once) with 1 or 2 intra-op threads, all with the graph rewrites
the runtime keeps (``session.CPU_DISABLED_OPTIMIZERS`` off); and 1 and 2 threads with every rewrite on
(``*_every_rewrite``, also compared with the same thread count directly: ``rewrites_off_vs_on``). Each round runs every setting
once, in a fresh random order, with a pause after each (as ``fps.py`` does), on random inputs
(``fps.random_feeds``); each setting's speed against 1 thread is ``fps.round_ratio`` (the median of the
per-round ratios, its 95% interval and verdict; > 1 = faster). Run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fps import random_feeds, round_ratio  # noqa: E402  (one home for random inputs and the by-round ratio)

from matrack_rt.session import CPU_DISABLED_OPTIMIZERS  # noqa: E402

# name -> (intra-op threads, inter-op threads, parallel execution, dynamic_block_base or None,
#          the onnxruntime rewrites turned off)
RUNTIME = CPU_DISABLED_OPTIMIZERS
SETTINGS = {
    "sequential_1": (1, 1, False, None, RUNTIME),
    "sequential_2": (2, 1, False, None, RUNTIME),
    "sequential_2_block2": (2, 1, False, 2, RUNTIME),
    "sequential_2_block4": (2, 1, False, 4, RUNTIME),
    "sequential_2_block8": (2, 1, False, 8, RUNTIME),
    "parallel_1x2": (1, 2, True, None, RUNTIME),
    "parallel_2x2": (2, 2, True, None, RUNTIME),
    "sequential_1_every_rewrite": (1, 1, False, None, ()),
    "sequential_2_every_rewrite": (2, 1, False, None, ()),
}
# the runtime's rewrites against every rewrite, at the same thread count (> 1: turning them off is faster)
PAIRS = {"rewrites_off_vs_on_1": ("sequential_1", "sequential_1_every_rewrite"),
         "rewrites_off_vs_on_2": ("sequential_2", "sequential_2_every_rewrite")}


def session(path: str, intra: int, inter: int, parallel: bool, block_base: int | None,
            disabled: tuple[str, ...] = RUNTIME) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = intra, inter
    so.execution_mode = ort.ExecutionMode.ORT_PARALLEL if parallel else ort.ExecutionMode.ORT_SEQUENTIAL
    if block_base:
        so.add_session_config_entry("session.dynamic_block_base", str(block_base))
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"], disabled_optimizers=list(disabled))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", help="graph 1 .onnx")
    ap.add_argument("--rounds", type=int, default=25)
    ap.add_argument("--runs", type=int, default=30, help="timed runs per setting and round (after 5 untimed)")
    ap.add_argument("--settle-ms", type=float, default=200.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.runs < 1:
        ap.error(f"--rounds and --runs must be >= 1, got {args.rounds}, {args.runs}")
    if not Path(args.model).is_file():
        ap.error(f"model {args.model} not found (expected a graph-1 .onnx file)")
    rng = np.random.default_rng(0)
    sessions = {name: session(args.model, *spec) for name, spec in SETTINGS.items()}
    feed = random_feeds(next(iter(sessions.values())), rng)
    times: dict[str, list[float]] = {name: [] for name in sessions}
    names = list(sessions)
    for _ in range(args.rounds):
        for k in rng.permutation(len(names)):
            s = sessions[names[k]]
            for _ in range(5):
                s.run(None, feed)
            t0 = time.perf_counter()
            for _ in range(args.runs):
                s.run(None, feed)
            times[names[k]].append((time.perf_counter() - t0) / args.runs * 1e3)
            time.sleep(args.settle_ms / 1e3)
    fps_rows = {name: {"round_fps": [1e3 / ms for ms in t]} for name, t in times.items()}
    rows = {name: {"intra_op_threads": SETTINGS[name][0], "inter_op_threads": SETTINGS[name][1],
                   "parallel": SETTINGS[name][2], "dynamic_block_base": SETTINGS[name][3],
                   "disabled_optimizers": list(SETTINGS[name][4]),
                   "median_ms": round(float(np.median(t)), 3),
                   "speed_vs_sequential_1": round_ratio(fps_rows[name], fps_rows["sequential_1"])}
            for name, t in times.items()}
    for name, r in rows.items():
        v = r["speed_vs_sequential_1"]
        print(f"{name:22s} {r['median_ms']:8.3f} ms  {v['median']:.3f}x the speed of 1 thread "
              f"{v.get('median_ci95', '')} {v.get('verdict', '')}")
    pairs = {label: round_ratio(fps_rows[a], fps_rows[b]) for label, (a, b) in PAIRS.items()}
    for label, v in pairs.items():
        print(f"{label:22s} {v['median']:.3f}x {v.get('median_ci95', '')} {v.get('verdict', '')}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"model": Path(args.model).name, "onnxruntime": ort.__version__,
                                         "rounds": args.rounds, "runs": args.runs, "settings": rows,
                                         "pairs": pairs}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
