#!/usr/bin/env python
"""What the tracker says while its target is hidden, on a synthetic set (UAVDark135 layout, NaN boxes where
the target is invisible): per sequence with a hidden span of 3+ frames, the frames it reported ``ok`` while
the target was out, and the frames from the target's return until it was back on it.

    python selection/hidden_targets.py data/synth_night_val2 runs/cand_X/matrack_edge.onnx [--json out.json]

Back on the target: ``ok`` and the box centre within the target's side (at least 5 px) of the true centre,
after the last hidden span. A tracker whose score means "the target is here" reports ``ok`` on few hidden
frames. Validation sets only: it reads the truth frame by frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from matrack_rt import Tracker
from matrack_rt.eval.datasets import load_dataset
from matrack_rt.eval.metrics import hidden_spans, on_target


def diagnose(model: str, root: str) -> dict:
    out = {}
    for seq in load_dataset("uavdark135", root):
        valid = seq.valid_mask()
        spans = hidden_spans(valid)
        if not spans:
            continue
        t = Tracker(model, intra_op_threads=1)
        t.init(cv2.imread(seq.frames[0]), tuple(seq.ground_truth[0]))
        hidden = np.zeros(len(seq), bool)
        for a, b in spans:
            hidden[a:b] = True
        ok_hidden, back, last_end = 0, None, spans[-1][1]
        for i in range(1, len(seq)):
            r = t.track(cv2.imread(seq.frames[i]))
            if hidden[i]:
                ok_hidden += r.ok
            elif valid[i] and i >= last_end and back is None and r.ok and on_target(r.box, seq.ground_truth[i]):
                back = i - last_end
        out[seq.name] = {"hidden_frames": int(hidden.sum()), "ok_while_hidden": ok_hidden, "frames_to_recover": back}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", help="a synthetic set (matrack-rt synth) or any UAVDark135-layout folder")
    ap.add_argument("model", help="graph 1 (.onnx; its NTC graph beside it)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    res = diagnose(args.model, args.root)
    ok = sum(r["ok_while_hidden"] for r in res.values())
    frames = sum(r["hidden_frames"] for r in res.values())
    back = [r["frames_to_recover"] for r in res.values() if r["frames_to_recover"] is not None]
    print(f"{len(res)} sequences with a hidden span; back on the target after it in {len(back)}"
          + (f" (median {np.median(back):.0f} frames)" if back else ""))
    print(f"'ok' on {ok} of {frames} hidden frames ({100 * ok / max(frames, 1):.1f}%)")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.model, "root": args.root, "sequences": res}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
