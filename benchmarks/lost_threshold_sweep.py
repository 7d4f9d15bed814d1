#!/usr/bin/env python
"""Choose the lost-target threshold on validation sequences (never the test set), and check the
NTC settings there too. Prints one JSON line; ``best_lost_threshold`` goes into the export.

    python benchmarks/lost_threshold_sweep.py MODEL.onnx VAL_ROOT   # VAL_ROOT: a `matrack-rt synth` folder
"""

from __future__ import annotations

import json
import sys

import cv2
import numpy as np

from matrack_rt import OnnxModel, Tracker
from matrack_rt.eval.datasets import load_dataset
from matrack_rt.eval.metrics import dataset_scores, ope_scores


def main(model_path: str, root: str) -> int:
    seqs = load_dataset("synthetic", root)
    frames = {s.name: [cv2.imread(f) for f in s.frames] for s in seqs}
    model = OnnxModel(model_path, providers=["CPUExecutionProvider"])

    def auc(**options) -> float:
        per = []
        for s in seqs:
            t = Tracker(model, **options)
            fr = frames[s.name]
            t.init(fr[0], s.ground_truth[0])
            boxes = [s.ground_truth[0]] + [t.track(f).box for f in fr[1:]]
            per.append(ope_scores(np.array(boxes), s.ground_truth))
        return round(100 * dataset_scores(per)["auc"], 2)

    res = {f"lost={thr}": auc(lost_threshold=thr) for thr in (0.0, 0.1, 0.2, 0.3)}
    best = max((v, float(k.split("=")[1])) for k, v in res.items())[1]
    res["no_updates"] = auc(lost_threshold=best, min_update_interval=10**6)
    res["paper_band"] = auc(lost_threshold=best, update_band=(0.3, 0.8))
    res["best_lost_threshold"] = best
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
