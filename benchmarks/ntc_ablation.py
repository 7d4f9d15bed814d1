#!/usr/bin/env python
"""Does the NTC earn its place? Track a dataset with template updates on (the model's band), off,
and with the paper's literal band (0.3, 0.8), on the same frames; report AUC, how often the NTC
ran and how often it replaced the template. Optionally sweep the lost-target handling first: the
threshold, then the lost-target search (``Tracker(lost_search=LostSearch(growth, max_scale, delay))``)
at the best one.

    python benchmarks/ntc_ablation.py MODEL.onnx --dataset otb --root ../shared/data/real/dev \
        [--lost-thresholds 0,0.1,0.2] [--lost-searches 1:1:0,1.5:3:3] [--restarts K] [--json out.json]

The NTC graph runs every ``min_update_interval`` frames while the target is not lost; the update
rate is updates / NTC runs. ``--restarts K`` runs every arm K times per sequence from later start
frames (``matrack-rt eval --restarts``): a steadier comparison of the arms on the same frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from matrack_rt import ConfigError, LostSearch, OnnxModel, Tracker
from matrack_rt.eval import dataset_scores, ope_scores
from matrack_rt.eval.datasets import load_dataset, restart_segments
from matrack_rt.eval.metrics import mean_of_runs


def run_arm(model, seqs, frames, restarts: int = 1, **options) -> dict:
    per, updates, ntc_runs, confidences, n_frames = [], 0, 0, [], 0
    per_seq = {}
    for seq in seqs:
        runs, seq_updates = [], 0
        for s in restart_segments(seq, restarts):
            t = Tracker(model, **options)
            fr = frames[seq.name][len(seq) - len(s):]
            t.init(fr[0], s.ground_truth[0])
            boxes = [s.ground_truth[0]]
            for f in fr[1:]:
                r = t.track(f)
                boxes.append(r.box)
                if not np.isnan(r.confidence):
                    ntc_runs += 1
                    confidences.append(r.confidence)
                seq_updates += r.template_updated
            runs.append(ope_scores(np.array(boxes), s.ground_truth))
            n_frames += len(fr) - 1
        scores = mean_of_runs(runs)
        per.append(scores)
        updates += seq_updates
        per_seq[seq.name] = {"auc": round(100 * scores["auc"], 2), "updates": seq_updates}
    ds = dataset_scores(per)
    return {
        "auc": round(100 * ds["auc"], 2), "precision": round(100 * ds["precision"], 2),
        "updates": updates, "ntc_runs": ntc_runs, "frames": n_frames,
        "update_rate": round(updates / ntc_runs, 3) if ntc_runs else 0.0,
        "sequences_with_updates": sum(v["updates"] > 0 for v in per_seq.values()),
        "confidence_mean": round(float(np.mean(confidences)), 3) if confidences else None,
        "per_sequence": per_seq,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", help="graph-1 .onnx (graph 2 beside it)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--root", required=True)
    ap.add_argument("--lost-thresholds", help="comma-separated thresholds to sweep first (updates on); "
                                              "a single value is used as it is")
    ap.add_argument("--lost-searches", help="lost-target searches to sweep next, comma-separated "
                                            "growth:max_scale:delay[:reacquire[:scan]] (1:1:0 = hold still)")
    ap.add_argument("--bands", help="more update bands to try, comma-separated low:high (e.g. 0.9:1,0.95:1)")
    ap.add_argument("--restarts", type=int, default=1, help="runs per sequence from later starts (1 = one pass)")
    ap.add_argument("--sweep-only", action="store_true",
                    help="stop after the sweeps (skip the updates on / off / band arms)")
    ap.add_argument("--json", help="write the result here too")
    args = ap.parse_args(argv)
    bands = []
    for item in (args.bands.split(",") if args.bands else []):
        try:
            low, high = (float(v) for v in item.split(":"))
        except ValueError:
            ap.error(f"--bands: {item!r} is not low:high")
        if not 0 <= low < high <= 1:
            ap.error(f"--bands: {item!r} needs 0 <= low < high <= 1")
        bands.append((low, high))
    searches = []
    for item in (args.lost_searches.split(",") if args.lost_searches else []):
        try:
            searches.append(LostSearch.parse(item, ":"))
        except ConfigError as exc:
            ap.error(f"--lost-searches: {exc}")
    if args.restarts < 1:
        ap.error(f"--restarts must be >= 1, got {args.restarts}")

    seqs = load_dataset(args.dataset, args.root)
    frames = {s.name: [cv2.imread(f) for f in s.frames] for s in seqs}
    model = OnnxModel(args.model, providers=["CPUExecutionProvider"], intra_op_threads=1)
    res: dict = {"model": Path(args.model).name, "dataset": args.dataset, "root": args.root,
                 "sequences": len(seqs), "restarts": args.restarts}
    options: dict = {}  # Tracker options shared by every arm
    if args.lost_thresholds:
        thresholds = [float(v) for v in args.lost_thresholds.split(",")]
        if len(thresholds) == 1:  # nothing to choose between: set it, no tracking pass
            options["lost_threshold"] = thresholds[0]
        else:
            sweep = {thr: run_arm(model, seqs, frames, args.restarts, lost_threshold=thr)["auc"] for thr in thresholds}
            res["lost_threshold_sweep"] = {str(k): v for k, v in sweep.items()}
            options["lost_threshold"] = max(sweep, key=lambda k: (sweep[k], -k))
        res["lost_threshold"] = options["lost_threshold"]
    if searches:
        sweep = {ls: run_arm(model, seqs, frames, args.restarts, lost_search=ls, **options)["auc"] for ls in searches}
        res["lost_search_sweep"] = {k.spec(":"): v for k, v in sweep.items()}
        # a tie goes to the narrower, later search
        best = max(sweep, key=lambda k: (sweep[k], -k.max_scale, -k.growth, k.delay))
        options["lost_search"] = best
        res["lost_search"] = dataclasses.asdict(best)
    if args.sweep_only:
        if not (args.lost_thresholds or searches):
            ap.error("--sweep-only needs --lost-thresholds or --lost-searches")
        _write_and_print(res, args.json)
        return 0
    res["updates_on"] = run_arm(model, seqs, frames, args.restarts, **options)
    res["updates_off"] = run_arm(model, seqs, frames, args.restarts, template_updates=False, **options)
    res["paper_band"] = run_arm(model, seqs, frames, args.restarts, update_band=(0.3, 0.8), **options)
    arms = ["updates_on", "updates_off", "paper_band"]
    for low, high in bands:
        arms.append(f"band_{low:g}_{high:g}")
        res[arms[-1]] = run_arm(model, seqs, frames, args.restarts, update_band=(low, high), **options)
    for arm in arms:
        r = res[arm]
        print(f"{arm:12s} AUC {r['auc']:5.1f}  updates {r['updates']:4d} / {r['ntc_runs']:4d} NTC runs "
              f"({r['sequences_with_updates']}/{len(seqs)} sequences), mean s_c {r['confidence_mean']}")
    _write_and_print(res, args.json)
    return 0


def _write_and_print(res: dict, json_path: str | None) -> None:
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(res, indent=2))
    print(json.dumps({k: v for k, v in res.items() if not isinstance(v, dict)}))


if __name__ == "__main__":
    sys.exit(main())
