#!/usr/bin/env python
"""Markdown tables for the README and the model card from a ``benchmarks/fps.py --json`` file,
with every row's by-round ratio to NanoTrack, its 95% interval and verdict (``fps.round_ratio``).

    python benchmarks/tables.py benchmarks/results/fps_cpu.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fps import round_ratio  # noqa: E402  (one home for the by-round ratio and its interval)


def main(path: str) -> int:
    rep = json.loads(Path(path).read_text())
    m = rep["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores, onnxruntime {m['onnxruntime']}; source: {rep['source']}; "
          f"{rep['frames']} frames after {rep['warmup']} warm-up.\n")
    print("| variant | provider | threads | FPS | p50 ms | p90 ms | p99 ms | graph 1 ms | NTC ms | crop ms | decode ms | outside sessions |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rep["results"]:
        if "fps" not in r:
            continue
        print(f"| {r['variant']} | {r['provider'].replace('ExecutionProvider', '')} | {r['threads']} | {r['fps']:.1f} | "
              f"{r['p50_ms']:.2f} | {r['p90_ms']:.2f} | {r['p99_ms']:.2f} | {r['graph1_ms']:.2f} | {r['ntc_ms']:.3f} | "
              f"{r['crop_ms']:.3f} | {r['decode_ms']:.3f} | {100 * r['outside_sessions_fraction']:.1f}% |")
    for r in rep.get("torch", []):
        print(f"| torch eager (reference) | - | {r['threads']} | {r['fps']:.1f} | {r['p50_ms']:.2f} | {r['p90_ms']:.2f} | "
              f"{r['p99_ms']:.2f} | {r['graph1_ms']:.2f} | {r['ntc_ms']:.3f} | | | |")
    if rep.get("peer"):
        p = rep["peer"]
        print(f"| {p['name']} | OpenCV DNN | - | {p['fps']:.1f} | {p['p50_ms']:.2f} | {p['p90_ms']:.2f} | {p['p99_ms']:.2f} | | | | | |")
    if rep.get("ratios"):
        print("\nRatios (same run): " + ", ".join(f"{k} = {v:.2f}x" for k, v in rep["ratios"].items()))
    peer = rep.get("peer") or {}
    if peer.get("round_fps"):
        print(f"\n| row vs {peer['name']}, by round | median | 95% interval | verdict |\n|---|---|---|---|")
        for r in rep["results"]:
            rr = round_ratio(r, peer) if r.get("round_fps") else {}
            if "median_ci95" in rr:
                lo, hi = rr["median_ci95"]
                print(f"| {r['variant']} {r.get('precision', '')} threads {r['threads']} spin {r.get('spin', True)} | "
                      f"{rr['median']:.2f}x | {lo:.2f}-{hi:.2f} | {rr['verdict']} |")
    if rep.get("drift"):
        print("\n| variant | AUC | P | P_norm | held-out sequences |\n|---|---|---|---|---|")
        for v, d in rep["drift"].items():
            print(f"| {v} | {100 * d['auc']:.1f} | {100 * d['precision']:.1f} | {100 * d['norm_precision']:.1f} | {d['sequences']} |")
    if rep.get("configs"):
        print("\n| config | tokens | params | GFLOPs | onnxruntime FPS | torch eager FPS | fraction of fp32 MatMul peak |")
        print("|---|---|---|---|---|---|---|")
        for c in rep["configs"]:
            print(f"| {c['config']} | {c['tokens']} | {c['params_m']:.1f}M | {c['gflops']:.2f} | {c['ort_fps']:.1f} | "
                  f"{c['torch_fps']:.1f} | {100 * c['ort_fraction_of_peak']:.0f}% of {c['matmul_peak_gflops']:.0f} GFLOP/s |")
    if rep.get("ablations"):
        print("\nAblations (same run): " + ", ".join(f"{k} {v:.2f}" for k, v in rep["ablations"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
