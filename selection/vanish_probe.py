#!/usr/bin/env python
"""Does a model say its target is gone? The shipped-model test's trial (``matrack_rt.eval.vanish``: the
target moved off a synthetic scene, ``ok`` must turn False within 5 frames, stay False and hold the box)
on that test's scene and on more scenes, per model file, before a candidate ships.

    python selection/vanish_probe.py runs/cand_X/gates/matrack_edge.int8.onnx models/matrack_edge.int8.onnx \
        --scenes 40 --names MATrack-X-int8gates,MATrack-edge-int8 --json out.json

The extra scenes use evaluation seeds EVAL_SEED_BASE + 4000 on (no evaluation or validation set uses them);
the test's scene is EVAL_SEED_BASE + 77. A scene counts only where the tracker was on its target the frame
before it left (a tiny target lost earlier says nothing about vanishing). Exit status 1 when a model fails
the test's scene, as the test would fail with that model shipped.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from matrack_rt import Tracker
from matrack_rt.eval.vanish import TEST_SCENE_SEED as TEST_SCENE
from matrack_rt.eval.vanish import summarize, vanish_trial
from matrack_rt.synth import EVAL_SEED_BASE

PROBE_SEED_BASE = EVAL_SEED_BASE + 4000


def probe(model: str, scenes: int, name: str | None = None) -> dict:
    seeds = [TEST_SCENE] + [PROBE_SEED_BASE + i for i in range(scenes)]
    trials = [vanish_trial(Tracker(model, intra_op_threads=1), s) for s in seeds]
    return {"name": name or model, "model": model, "test_scene_passed": trials[0].passed,
            "more_scenes": summarize(trials[1:]), "trials": [asdict(t) | {"passed": t.passed} for t in trials]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", help="graph-1 files (.onnx; the NTC graph beside each)")
    ap.add_argument("--scenes", type=int, default=40, help="scenes besides the test's (default 40)")
    ap.add_argument("--names", help="comma-separated row names, one per model (selection/ship_check.py --vanish "
                    "reads rows by the names of the result folders)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.scenes < 0:
        ap.error(f"--scenes must be >= 0, got {args.scenes}")
    names = args.names.split(",") if args.names else [None] * len(args.models)
    if len(names) != len(args.models):
        ap.error(f"--names gives {len(names)} names for {len(args.models)} models")
    for m in args.models:
        if not Path(m).is_file():
            ap.error(f"no model file {m}")
    rows = [probe(m, args.scenes, n) for m, n in zip(args.models, names)]
    for r in rows:
        t, m = r["trials"][0], r["more_scenes"]
        print(f"{r['name']}: test scene {'passed' if r['test_scene_passed'] else 'FAILED'} "
              f"(first scores {list(t['scores'][:6])}); of {m['trials']} more scenes it followed the target in "
              f"{m['followed']} until it left, passed {m['passed']} ({100 * m['pass_rate']:.0f}%), never said lost "
              f"in {m['never_lost']}, median first lost frame {m['median_first_lost']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"scenes": args.scenes, "rows": rows}, indent=2))
    return 0 if all(r["test_scene_passed"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
