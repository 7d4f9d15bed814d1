#!/usr/bin/env python
"""Experiment: what the dynamic template's crop box is worth (rule 41, ``ship_rule_session43.txt``).

    python benchmarks/template_probe.py MODEL.onnx DATASET ROOT MODES [RESTARTS] [WORKERS]

MODES is a comma-separated list of:
``tracked``  the tracker as it ships: a candidate dynamic template is cropped on the tracker's own box;
``truth``    the candidate is cropped on the frame's ground-truth box instead (the NTC still decides whether it
             replaces the dynamic template; a frame without a valid box falls back to the tracker's box);
``jitter``   the ground-truth box jittered as training's ``jitter.dynamic_template_scale`` 0.13 /
             ``dynamic_template_center`` 0.25 jitter it (seeded per sequence);
``frozen``   no template updates: the dynamic template stays the first frame's;
``refine``   a second look (rule 45): graph 1 runs once more on a search crop centred on the tracker's new box and
             the candidate is cropped on the box that run decodes.
Prints the mean AUC (x100) and the per-sequence AUCs per mode, WORKERS (default 2) processes of 1 thread each;
with RESTARTS > 1 a sequence's AUC is its mean over that many restarts (``matrack-rt eval --restarts``).
"""

from __future__ import annotations

import multiprocessing as mp
import sys

import cv2
import numpy as np

from matrack_rt.eval.datasets import load_dataset, restart_segments
from matrack_rt.eval.metrics import ope_scores
from matrack_rt.eval.runner import run_sequence
from matrack_rt.tracker import Tracker, search_region
from matrack_rt.train.data import _jittered_box

MODES = ("tracked", "truth", "jitter", "frozen", "refine")
JITTER_SCALE, JITTER_CENTER = 0.13, 0.25  # rule 41's training setting


class TemplateProbeTracker(Tracker):
    """The shipped tracker with the candidate dynamic template cropped on another box."""

    def __init__(self, model, mode: str, truth: np.ndarray, valid: np.ndarray, seed: int) -> None:
        super().__init__(model, intra_op_threads=1, template_updates=mode != "frozen")
        self.mode, self.truth, self.valid, self.rng = mode, truth, valid, np.random.default_rng(seed)

    def _template(self, img, box):
        if self._state is None or self.mode in ("tracked", "frozen"):  # init, or the tracker as it ships
            return super()._template(img, box)
        if self.mode == "refine":
            return super()._template(img, self._second_look(img, box))
        index = self._state.frame_index + 1  # track() asks before it moves the frame index on
        if not self.valid[index]:
            return super()._template(img, box)
        gt = self.truth[index]
        if self.mode == "jitter":
            gt = _jittered_box(gt, JITTER_SCALE, JITTER_CENTER, self.rng)
        return super()._template(img, gt)

    def _second_look(self, img, box):
        """The box graph 1 decodes on a search crop centred on ``box``, as the tracker decodes its own."""
        info = search_region(box, self._meta)
        _, box_n, _ = self._look(img, info, self.window)
        return self._frame_box(box_n, info)


def _auc(job) -> float:
    model, dataset, root, name, mode, segment, restarts = job
    cv2.setNumThreads(1)
    seq = restart_segments(load_dataset(dataset, root, [name])[0], restarts)[segment]
    tracker = TemplateProbeTracker(model, mode, np.asarray(seq.ground_truth, np.float64), seq.valid_mask(),
                                   seed=segment)
    boxes, _ = run_sequence(tracker, seq)
    return ope_scores(boxes, seq.ground_truth)["auc"]


def main(argv: list[str]) -> int:
    if len(argv) not in (4, 5, 6):
        print(__doc__, file=sys.stderr)
        return 2
    model, dataset, root, modes = argv[0], argv[1], argv[2], argv[3].split(",")
    bad = [m for m in modes if m not in MODES]
    if bad:
        print(f"unknown mode(s) {bad}; expected some of {', '.join(MODES)}", file=sys.stderr)
        return 2
    restarts = int(argv[4]) if len(argv) >= 5 else 1
    workers = int(argv[5]) if len(argv) == 6 else 2
    seqs = load_dataset(dataset, root)
    counts = [len(restart_segments(s, restarts)) for s in seqs]
    ends = np.cumsum([0, *counts])
    with mp.get_context("spawn").Pool(workers) as pool:
        for mode in modes:
            jobs = [(model, dataset, root, s.name, mode, k, restarts) for s, c in zip(seqs, counts) for k in range(c)]
            flat = pool.map(_auc, jobs)
            aucs = [np.mean(flat[ends[i]:ends[i + 1]]) for i in range(len(seqs))]
            print(mode, f"AUC {100 * np.mean(aucs):.2f}", " ".join(f"{100 * a:.0f}" for a in aucs), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
