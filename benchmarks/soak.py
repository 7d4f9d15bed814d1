#!/usr/bin/env python
"""Soak: many frames through one tracker, and several trackers sharing one model in threads.

    python benchmarks/soak.py [--model M.onnx] [--frames 10000] [--reinit-every 500] [--threads 4]
                              [--window 1000] [--json benchmarks/results/soak_cpu.json]

Part 1 tracks ``--frames`` frames with one ``Tracker`` (a synthetic night clip played forwards and
backwards, re-initialized on the true box every ``--reinit-every`` frames), recording the resident
set size (RSS) and p50/p99 latency per ``--window`` frames. Part 2 runs ``--threads`` trackers
that share one ``OnnxModel``, one per thread, each on its own clip, and checks their boxes equal
those of the same trackers run one after another. Results as JSON (a benchmark, not a test: the
figures depend on the machine; run it on a quiet one).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np

from matrack_rt import OnnxModel, Tracker, default_model_path
from matrack_rt.loader import onnx_model
from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, make_sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fps import machine  # noqa: E402


def rss_mb() -> float:
    """Resident set size of this process (Linux /proc; ru_maxrss elsewhere is the peak, not now)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def pingpong(n: int) -> list[int]:
    """Frame indices 0..n-1, n-2..1, 0.. so a short clip plays for as long as needed, smoothly."""
    return list(range(n)) + list(range(n - 2, 0, -1))


def soak_one(model: OnnxModel, frames, boxes, total: int, reinit_every: int, window: int) -> dict:
    order = pingpong(len(frames))
    tracker = Tracker(model)
    windows, lat = [], []
    t_start = time.perf_counter()
    for i in range(total):
        k = order[i % len(order)]
        if i % reinit_every == 0:
            tracker.init(frames[k], boxes[k])
            continue
        t0 = time.perf_counter()
        tracker.track(frames[k])
        lat.append(time.perf_counter() - t0)
        if (i + 1) % window == 0:
            ms = sorted(v * 1000 for v in lat)
            windows.append({"end_frame": i + 1, "rss_mb": round(rss_mb(), 2),
                            "p50_ms": round(statistics.median(ms), 3),
                            "p99_ms": round(ms[int(0.99 * (len(ms) - 1))], 3)})
            lat = []
    first, last = windows[0], windows[-1]
    return {
        "frames": total, "reinit_every": reinit_every, "window": window,
        "seconds": round(time.perf_counter() - t_start, 2), "windows": windows,
        # growth after warm-up: from the end of the first window to the end of the last
        "rss_growth_mb": round(last["rss_mb"] - first["rss_mb"], 2),
        "p50_last_over_first": round(last["p50_ms"] / first["p50_ms"], 3),
    }


def run_clip(model: OnnxModel, frames, box) -> list[tuple]:
    t = Tracker(model)
    t.init(frames[0], box)
    return [t.track(f).box for f in frames[1:]]


def threaded(model: OnnxModel, clips, n_threads: int) -> dict:
    sequential = [run_clip(model, fr, b) for fr, b in clips]
    results: list = [None] * n_threads
    t0 = time.perf_counter()
    threads = [threading.Thread(target=lambda i=i: results.__setitem__(i, run_clip(model, *clips[i])))
               for i in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    seconds = time.perf_counter() - t0
    equal = all(np.array_equal(np.array(a), np.array(b)) for a, b in zip(results, sequential))
    frames = sum(len(fr) - 1 for fr, _ in clips)
    return {"threads": n_threads, "frames": frames, "seconds": round(seconds, 2),
            "fps_total": round(frames / seconds, 1), "threaded_equals_sequential": bool(equal)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(default_model_path()))
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--reinit-every", type=int, default=500)
    ap.add_argument("--window", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=4)
    ap.add_argument("--thread-frames", type=int, default=300, help="frames per threaded tracker")
    ap.add_argument("--intra-op-threads", type=int, default=1)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.frames < 2 * args.window or args.window < 10:
        ap.error("--frames must cover at least two windows of at least 10 frames")

    cfg = SceneConfig(width=480, height=360, backgrounds="procedural")
    seq = make_sequence(EVAL_SEED_BASE + 7, 200, cfg)
    model = onnx_model(args.model, providers=["CPUExecutionProvider"], intra_op_threads=args.intra_op_threads)
    res = {"model": Path(args.model).name, "machine": machine(),
           "intra_op_threads": args.intra_op_threads, "rss_start_mb": round(rss_mb(), 2)}
    res["single"] = soak_one(model, seq.frames, seq.boxes, args.frames, args.reinit_every, args.window)
    clips = []
    for k in range(args.threads):
        s = make_sequence(EVAL_SEED_BASE + 100 + k, args.thread_frames, cfg)
        clips.append((s.frames, s.boxes[0]))
    res["shared_model_threads"] = threaded(model, clips, args.threads)
    res["rss_end_mb"] = round(rss_mb(), 2)
    s = res["single"]
    print(f"{s['frames']} frames: RSS growth after warm-up {s['rss_growth_mb']:+.2f} MB, p50 last/first "
          f"{s['p50_last_over_first']:.3f}; {args.threads} threads sharing one model: "
          f"equal to sequential = {res['shared_model_threads']['threaded_equals_sequential']}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
