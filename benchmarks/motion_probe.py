#!/usr/bin/env python
"""Experiment: a constant-velocity search centre and box-size smoothing on top of the tracker.

    python benchmarks/motion_probe.py MODEL.onnx DATASET ROOT GRID_JSON [RESTARTS]

GRID_JSON is a list of settings, e.g. '[{}, {"gain": 1.0, "momentum": 0.6}, {"size_lr": 0.7}]':
``gain`` x the velocity (an EMA of the box centre's displacement with ``momentum``) shifts the search
crop's centre (0 = the tracker as it ships), ``size_lr`` < 1 blends the new box size with the last
(pysot's size learning rate). Prints the mean AUC (x100) and the per-sequence AUCs per setting, 2
processes of 1 thread each; with RESTARTS > 1 a sequence's AUC is its mean over that many restarts
(``matrack-rt eval --restarts``). Session 12 measured it and did not adopt it (the model card says why).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
from dataclasses import replace

import cv2
import numpy as np

from matrack_rt.eval.datasets import load_dataset, restart_segments
from matrack_rt.eval.metrics import ope_scores
from matrack_rt.eval.runner import run_sequence
from matrack_rt.tracker import Tracker


class MotionTracker(Tracker):
    """The shipped tracker with its search crop centred on a predicted position."""

    def __init__(self, model, gain: float = 0.0, momentum: float = 0.5, size_lr: float = 1.0) -> None:
        super().__init__(model, intra_op_threads=1)
        self.gain, self.momentum, self.size_lr = gain, momentum, size_lr
        self.velocity = np.zeros(2)

    def init(self, frame, box) -> None:
        super().init(frame, box)
        self.velocity = np.zeros(2)

    def track(self, frame):
        prev = self._state.box.copy()
        shifted = prev.copy()
        shifted[:2] += self.gain * self.velocity
        self._state = replace(self._state, box=shifted)  # the crop follows the predicted centre
        result = super().track(frame)
        box = self._state.box.copy()
        if result.ok:
            if self.size_lr < 1:
                centre = box[:2] + box[2:] / 2
                size = (1 - self.size_lr) * prev[2:] + self.size_lr * box[2:]
                box = np.r_[centre - size / 2, size]
            step = (box[:2] + box[2:] / 2) - (prev[:2] + prev[2:] / 2)
            self.velocity = self.momentum * self.velocity + (1 - self.momentum) * step
        else:
            box = prev  # lost: the box stays where it was, not at the predicted centre
            self.velocity *= 0.5
        self._state = replace(self._state, box=box)
        return result


def _auc(job) -> float:
    model, dataset, root, name, params, segment, restarts = job
    cv2.setNumThreads(1)
    seq = restart_segments(load_dataset(dataset, root, [name])[0], restarts)[segment]
    boxes, _ = run_sequence(MotionTracker(model, **params), seq)
    return ope_scores(boxes, seq.ground_truth)["auc"]


def main(argv: list[str]) -> int:
    if len(argv) not in (4, 5):
        print(__doc__, file=sys.stderr)
        return 2
    model, dataset, root, grid = argv[0], argv[1], argv[2], json.loads(argv[3])
    restarts = int(argv[4]) if len(argv) == 5 else 1
    seqs = load_dataset(dataset, root)
    counts = [len(restart_segments(s, restarts)) for s in seqs]
    ends = np.cumsum([0, *counts])
    with mp.get_context("spawn").Pool(2) as pool:
        for params in grid:
            jobs = [(model, dataset, root, s.name, params, k, restarts) for s, c in zip(seqs, counts) for k in range(c)]
            flat = pool.map(_auc, jobs)
            aucs = [np.mean(flat[ends[i]:ends[i + 1]]) for i in range(len(seqs))]
            print(json.dumps(params), f"AUC {100 * np.mean(aucs):.2f}", " ".join(f"{100 * a:.0f}" for a in aucs), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
