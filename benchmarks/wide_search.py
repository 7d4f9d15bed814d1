#!/usr/bin/env python
"""How often a widened search region finds a visible target, per widening factor (the lost search's
regions, :class:`matrack_rt.LostSearch`): the template from frame 0, the region centred on the true box
(and once shifted by a quarter of its side), graph 1 run once, no window, a hit when the peak's box has
IoU > 0.5 with the truth.

    python benchmarks/wide_search.py data/synth_night_val2 runs/cand_X/matrack_edge.onnx [--json out.json]

A model that finds the target only in its ordinary region cannot re-acquire a target that reappears
a few sizes away, whatever the lost search's settings: read this before sweeping them. Validation sets
only: it reads the truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from matrack_rt.eval.datasets import load_dataset
from matrack_rt.eval.metrics import overlap_ratio
from matrack_rt.geometry import crop, cxcywh_to_xywh, decode_peak
from matrack_rt.session import OnnxModel, encode_templates
from matrack_rt.tracker import search_region, template_region

WIDENS = (1.0, 1.5, 2.0, 3.0)
OFFSETS = (0.0, 0.25)  # of the region's side


def region_hits(model: OnnxModel, frame: np.ndarray, tokens: np.ndarray, truth: np.ndarray, widen: float,
                offset: float, angle: float) -> tuple[bool, float]:
    """(IoU > 0.5, peak score) of graph 1 on a region ``widen`` times the ordinary one around ``truth``,
    its centre moved by ``offset`` of its side towards ``angle`` (radians)."""
    m = model.metadata
    info = search_region(truth, m, widen)
    side = m.search_size / info.scale
    info = replace(info, x0=info.x0 + offset * side * np.cos(angle), y0=info.y0 + offset * side * np.sin(angle))
    out = model.run_graph1(tokens, crop(frame, info)[None])
    box_n, score, _ = decode_peak(out["score_map"][0, 0], out["size_map"][0], out["offset_map"][0], None)
    box = info.to_frame(cxcywh_to_xywh(box_n * m.search_size))
    return bool(overlap_ratio(box[None], truth[None])[0] > 0.5), float(score)


def measure(model_path: str, root: str, dataset: str = "uavdark135", every: int = 6, seed: int = 0) -> dict:
    model = OnnxModel(model_path, intra_op_threads=1)
    m = model.metadata
    rng = np.random.default_rng(seed)
    hits: dict[tuple[float, float], list[tuple[bool, float]]] = {(w, o): [] for w in WIDENS for o in OFFSETS}
    for seq in load_dataset(dataset, root):
        valid = seq.valid_mask()
        first = cv2.imread(seq.frames[0])
        t = crop(first, template_region(seq.ground_truth[0], m))[None]
        tokens = encode_templates(model, t, t)
        for i in range(1, len(seq), every):
            if not valid[i]:
                continue
            frame = cv2.imread(seq.frames[i])
            for (w, o), rows in hits.items():
                rows.append(region_hits(model, frame, tokens, seq.ground_truth[i], w, o, rng.uniform(0, 2 * np.pi)))
    out = []
    for (w, o), rows in hits.items():
        found = [s for h, s in rows if h]
        out.append({"widen": w, "offset": o, "regions": len(rows), "hit_rate": len(found) / max(len(rows), 1),
                    "median_hit_score": float(np.median(found)) if found else None})
    return {"model": model_path, "root": root, "every": every, "rows": out}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="a synthetic set (matrack-rt synth) or any UAVDark135-layout folder")
    ap.add_argument("model", help="graph 1 (.onnx; its NTC graph beside it)")
    ap.add_argument("--dataset", default="uavdark135", help="layout of root (default: uavdark135, as synth writes)")
    ap.add_argument("--every", type=int, default=6, help="every Nth frame (default 6)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error(f"--every must be >= 1, got {args.every}")
    res = measure(args.model, args.root, args.dataset, args.every)
    for r in res["rows"]:
        score = "-" if r["median_hit_score"] is None else f"{r['median_hit_score']:.3f}"
        print(f"widen {r['widen']:.1f} offset {r['offset']:.2f}: found in {100 * r['hit_rate']:.1f}% of "
              f"{r['regions']} regions (median score of a hit {score})")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
