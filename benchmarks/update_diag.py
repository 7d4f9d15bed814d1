#!/usr/bin/env python
"""Diagnostic: how good the boxes are that the dynamic template's candidates are cropped on (rule 42,
``ship_rule_session43.txt``).

    python benchmarks/update_diag.py MODEL.onnx DATASET ROOT [OUT.npz]

Tracks every sequence once (the tracker as it ships, 1 thread) and, at every NTC run, records the frame's peak
score, s_c, whether the candidate replaced the dynamic template, and the IoU of the box it was cropped on with the
truth (-1 where the frame has no valid visible box, ``Sequence.valid_mask``). Prints how many taken candidates came from boxes with IoU < 0.5 (or
from frames without the target) and whether a peak-score floor would keep them out: the floor that drops 50% / 75%
of them and the share of the other taken candidates it keeps. Session 43 read it on the synthetic validation sets
(update_diag_session43.txt).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from matrack_rt.eval.datasets import load_dataset
from matrack_rt.tracker import Tracker


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two (x, y, w, h) boxes. Not ``metrics.overlap_ratio``: its pysot rule counts a truth box touching the
    frame's top or left edge (x or y = 0) as no box, and such frames are where targets leave."""
    w = min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0])
    h = min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1])
    inter = max(0.0, w) * max(0.0, h)
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


def ntc_rows(model: str, dataset: str, root: str) -> np.ndarray:
    """(sequence, frame, peak score, s_c, taken, IoU) per NTC run."""
    rows = []
    for k, seq in enumerate(load_dataset(dataset, root)):
        tracker = Tracker(model, intra_op_threads=1)
        gt, valid = np.asarray(seq.ground_truth, np.float64), seq.valid_mask()
        for i, path in enumerate(seq.frames):
            frame = cv2.imread(path, cv2.IMREAD_COLOR)
            if i == 0:
                tracker.init(frame, gt[0])
                continue
            r = tracker.track(frame)
            if np.isnan(r.confidence):
                continue  # the NTC did not run on this frame
            iou = box_iou(np.asarray(r.box), gt[i]) if valid[i] else -1.0
            rows.append((k, i, r.score, r.confidence, float(r.template_updated), iou))
    return np.array(rows, np.float64).reshape(-1, 6)


def summary(rows: np.ndarray) -> list[str]:
    taken = rows[:, 4] > 0
    bad = taken & (rows[:, 5] < 0.5)  # a wrong box, or no target on the frame (IoU -1)
    good = taken & (rows[:, 5] >= 0.5)
    lines = [f"NTC runs {len(rows)}, taken {taken.sum()}, taken with IoU < 0.5 {bad.sum()} "
             f"({100 * bad.sum() / max(1, taken.sum()):.0f}%)"]
    if bad.any() and good.any():
        for q in (0.5, 0.75):
            floor = float(np.quantile(rows[bad, 2], q))
            lines.append(f"  floor dropping {100 * q:.0f}% of the bad taken: peak score {floor:.3f}, keeps "
                         f"{100 * (rows[good, 2] >= floor).mean():.0f}% of the good taken")
        qs = [0.1, 0.25, 0.5, 0.75, 0.9]
        lines.append(f"  peak score quantiles (10/25/50/75/90): bad {np.quantile(rows[bad, 2], qs).round(3)} "
                     f"good {np.quantile(rows[good, 2], qs).round(3)}")
    return lines


def main(argv: list[str]) -> int:
    if len(argv) not in (3, 4):
        print(__doc__, file=sys.stderr)
        return 2
    cv2.setNumThreads(1)
    rows = ntc_rows(*argv[:3])
    if len(argv) == 4:
        np.savez(argv[3], rows=rows)
    print(f"{argv[0]} {argv[2]}:", *summary(rows), sep="\n")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
