"""Per-frame speed of the torch reference model on a GPU (or any torch device), batch 1.

    python benchmarks/gpu_torch.py [--configs edge,base] [--dtypes fp32,bf16,fp16] [--modes eager,compile]
                                   [--device cuda] [--frames 300] [--warmup 30] --json OUT.json

What a frame costs on the device: graph 1's work (``predict_tokens``: search stem, MHB alignment,
O-ViT/AKTG blocks, head) on fresh random search crops, template tokens encoded once (as the runtime
does); the NTC + template encoding (graph 2) timed separately, as it runs at most every 10th frame.
Timing as ``benchmarks/fps.py``: per-call wall time after warm-up (here with ``torch.cuda.synchronize``
around each call), p50 / p90 / p99 and FPS = 1 / mean. ``--checkpoint`` times trained weights (the
shipped edge model); otherwise weights are random (speed does not depend on them). Nothing is
asserted about speed: the JSON is the result. For a machine with torch + CUDA and no onnxruntime-gpu
(``benchmarks/gpu.sh`` is the onnxruntime-gpu path).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from fps import percentiles  # noqa: E402  (the same statistics as the CPU benchmark)
from matrack_rt.model import build_model, count_parameters, load_checkpoint  # noqa: E402
from matrack_rt.model.matrack import count_graph_flops  # noqa: E402

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, device: torch.device, n: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    _sync(device)
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        _sync(device)
        ts.append(time.perf_counter() - t)
    row = percentiles(ts)
    return {**row, "fps": 1000 / row["mean_ms"]}


def bench(model, device: torch.device, dtype: str, mode: str, frames: int, warmup: int, seed: int = 0) -> dict:
    """One row: graph-1 work per frame and graph-2 work per call, at ``dtype`` under ``mode``."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    crops = {k: v.to(device) for k, v in model.example_inputs(generator=g).items()}
    searches = [torch.randint(0, 256, (1, cfg.search_size, cfg.search_size, 3), dtype=torch.uint8, generator=g).to(device)
                for _ in range(8)]
    # fp32: plain; bf16 / fp16: autocast (weights stay fp32, matmuls and convs run in the low precision)
    autocast = torch.autocast(device.type, dtype=DTYPES[dtype], enabled=dtype != "fp32")
    g1 = model.predict_tokens
    if mode == "compile":
        g1 = torch.compile(model.predict_tokens, dynamic=False)
    with torch.no_grad(), autocast:
        tokens = model.encode_templates(crops["template_static"], crops["template_dynamic"])
        out = model.predict_tokens(tokens, crops["search"])
        i = 0

        def frame():
            nonlocal i
            i += 1
            return g1(tokens, searches[i % len(searches)])

        t0 = time.perf_counter()
        frame()  # the first call compiles under torch.compile
        _sync(device)
        first_ms = (time.perf_counter() - t0) * 1000
        row = _time(frame, device, frames, warmup)

        def graph2():
            model.confidence(out["search_tokens"], out["dynamic_tokens"])
            model.encode_templates(crops["template_static"], crops["template_dynamic"])

        row2 = _time(graph2, device, max(10, frames // 10), 3)
    return {"config": cfg.name, "dtype": dtype, "mode": mode, "first_call_ms": first_ms, **row,
            "graph2_p50_ms": row2["p50_ms"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="edge,base")
    ap.add_argument("--checkpoint", help="weights for the edge rows (e.g. checkpoints/matrack_edge.pt, the shipped model's)")
    ap.add_argument("--dtypes", default="fp32,bf16,fp16")
    ap.add_argument("--modes", default="eager,compile")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--json", type=Path, required=True)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda but torch sees no CUDA device")
    dtypes = [d for d in args.dtypes.split(",") if d]
    bad = [d for d in dtypes if d not in DTYPES]
    if bad:
        sys.exit(f"unknown dtypes {bad}; expected some of {sorted(DTYPES)}")
    modes = [m for m in args.modes.split(",") if m]
    if not set(modes) <= {"eager", "compile"}:
        sys.exit(f"modes must be eager and/or compile, got {modes}")
    report = {"machine": {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
                          "torch": torch.__version__, "cuda": torch.version.cuda, "python": platform.python_version()},
              "frames": args.frames, "warmup": args.warmup, "rows": [], "configs": {}}
    for name in [c for c in args.configs.split(",") if c]:
        if name == "edge" and args.checkpoint:
            model = load_checkpoint(args.checkpoint)
        else:
            model = build_model(name, seed=0)
        model = model.eval().to(device)
        g1_flops, g2_flops = count_graph_flops(model.cpu())
        model.to(device)
        report["configs"][name] = {"params_m": count_parameters(model) / 1e6, "graph1_gflops": g1_flops / 1e9,
                                   "graph2_gflops": g2_flops / 1e9,
                                   "weights": args.checkpoint if name == "edge" and args.checkpoint else "random init",
                                   "depth": model.config.depth}
        for dtype in dtypes:
            for mode in modes:
                try:
                    row = bench(model, device, dtype, mode, args.frames, args.warmup)
                except Exception as exc:  # e.g. no Triton for torch.compile: record it, go on
                    row = {"config": name, "dtype": dtype, "mode": mode, "error": f"{type(exc).__name__}: {exc}"[:500]}
                report["rows"].append(row)
                print(json.dumps(row), flush=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
