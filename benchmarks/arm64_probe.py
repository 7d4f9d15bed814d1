#!/usr/bin/env python
"""What one CPU makes of the shipped model: the half of ``benchmarks/arm64.py`` that runs on each side.

    python benchmarks/arm64_probe.py SEQUENCE OUT.npz [--frames 120] [--inputs 3]

Needs the runtime only (numpy, OpenCV, onnxruntime; no torch), so it runs as it is inside the arm64 root
against the installed wheel. For both shipped variants (fp32, int8) it writes to OUT.npz:
- each graph's outputs on ``--inputs`` fresh random feeds (numpy's PCG64 draws the same values everywhere);
- ``Tracker`` on the first ``--frames`` frames of SEQUENCE (an OTB-layout folder, decoded here by OpenCV as a
  device would): boxes, ``ok``, ``template_updated`` per frame;
- the process's RSS with the runtime imported, and after ``init`` of the default (int8) model on the first frame
  (the first model this process loads: a later one would count what the first left behind);
- a digest of the decoded frames, onnxruntime's version and providers, and the machine.
Graph 1 runs on one thread on both sides: the comparison is then of kernels, not of thread scheduling.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import platform
import sys

import cv2
import numpy as np
import onnxruntime as ort

from matrack_rt import OnnxModel, Tracker, default_model_path
from matrack_rt.eval.datasets import read_otb
from matrack_rt.graph_io import GRAPH1_OUTPUTS, GRAPH2_OUTPUTS, fp32_graph_of

def variant_paths() -> dict[str, str]:
    """int8 first: what Tracker() loads, measured in a process that has loaded nothing else."""
    int8 = default_model_path()
    return {"int8": str(int8), "fp32": str(fp32_graph_of(int8))}


def rss_mb() -> float:
    """Resident set size now (under qemu-user: the emulator's, which holds the guest's)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def random_feeds(model: OnnxModel, n: int, seed: int = 0):
    """``n`` (graph-1 feed, graph-2 feed) pairs of fresh random values shaped as the model's inputs."""
    rng = np.random.default_rng(seed)
    m, shapes = model.metadata, model.metadata.token_shapes
    t, s = m.template_size, m.search_size
    for _ in range(n):
        g1 = {"template_tokens": rng.standard_normal(shapes["template_tokens"]).astype(np.float32),
              "search": rng.integers(0, 256, (1, s, s, 3), dtype=np.uint8)}
        g2 = {"search_tokens": rng.standard_normal(shapes["search_tokens"]).astype(np.float32),
              "dynamic_tokens": rng.standard_normal(shapes["dynamic_tokens"]).astype(np.float32),
              "template_static": rng.integers(0, 256, (1, t, t, 3), dtype=np.uint8),
              "template_dynamic": rng.integers(0, 256, (1, t, t, 3), dtype=np.uint8)}
        yield g1, g2


def probe(sequence: str, frames: int, inputs: int) -> dict[str, np.ndarray]:
    seq = next(iter(read_otb(sequence)))
    paths = seq.frames[:frames]
    first = cv2.imread(paths[0])
    if first is None or len(paths) < 2:
        raise SystemExit(f"arm64_probe: cannot read {frames} frames of {sequence}")
    info = {"onnxruntime": ort.__version__, "providers": ort.get_available_providers(), "numpy": np.__version__,
            "opencv": cv2.__version__, "machine": platform.machine(), "python": platform.python_version(),
            "rss_runtime_imported_mb": round(rss_mb(), 1)}
    out: dict[str, np.ndarray] = {"ground_truth": seq.ground_truth[: len(paths)]}
    images = None
    for variant, path in variant_paths().items():
        model = OnnxModel(path, providers=["CPUExecutionProvider"], intra_op_threads=1)
        tracker = Tracker(model)
        tracker.init(first, seq.ground_truth[0])
        if variant == "int8":  # the first model this process loads, one frame decoded: the tracker's own memory
            info["rss_after_init_mb"] = round(rss_mb(), 1)
        if images is None:
            images = [first] + [cv2.imread(p) for p in paths[1:]]
            if any(im is None for im in images):
                raise SystemExit(f"arm64_probe: cannot read {frames} frames of {sequence}")
            info.update(frames=len(images), frames_sha256=hashlib.sha256(b"".join(im.tobytes() for im in images)).hexdigest())
        results = [tracker.track(im) for im in images[1:]]
        out[f"{variant}/boxes"] = np.array([seq.ground_truth[0]] + [r.box for r in results], np.float64)
        out[f"{variant}/ok"] = np.array([True] + [r.ok for r in results])
        out[f"{variant}/updated"] = np.array([False] + [r.template_updated for r in results])
        for i, (g1, g2) in enumerate(random_feeds(model, inputs)):
            for name, value in model.run_graph1(**g1).items():
                out[f"{variant}/graph1/{i}/{name}"] = value
            conf, tokens = model.run_ntc(**g2)
            out[f"{variant}/graph2/{i}/confidence"] = np.float32(conf)
            out[f"{variant}/graph2/{i}/template_tokens"] = tokens
    out["info"] = np.array(json.dumps(info))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence", help="an OTB-layout sequence folder (img/*.jpg, groundtruth_rect.txt)")
    ap.add_argument("out", help="the .npz to write")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--inputs", type=int, default=3, help="random feeds per graph")
    args = ap.parse_args(argv)
    np.savez(args.out, **probe(args.sequence, args.frames, args.inputs))
    print(f"arm64_probe: {platform.machine()} wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
