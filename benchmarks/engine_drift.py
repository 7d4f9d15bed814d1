#!/usr/bin/env python
"""AUC drift of other engines against onnxruntime fp32, written as the model's engine checks.

    python benchmarks/engine_drift.py [MODEL.onnx] --engines openvino-bf16,openvino-f32 \
        [--dev ../shared/data/real/dev] [--synthetic data/synth_night_eval] [--workers 2] \
        [--restarts 5] [--results results/engine_drift] [--out MODEL.engines.json]

Tracks both sets with ``matrack-rt eval``'s runner (the model's own settings) on onnxruntime fp32 and on
each engine, the same frames for all, and writes ``<fp32 name>.engines.json`` beside the
fp32 graph: per engine and set the AUC, the reference AUC and their difference (``drift``), with the
model id and this command. ``matrack-rt calibrate --engines`` lets an engine compete only when each
drift is within ``matrack_rt.calibration.DRIFT_BOUND`` (1 AUC point, the bound a shipped
variant keeps). The file is written whole at the end (a failed run leaves the old one as it was).

``--restarts K`` reads each set as the mean over K runs per sequence from later start frames (``matrack-rt
eval --restarts``). One pass is chaotic: OpenVINO f32, equal to onnxruntime to 1e-6 per call, drifted
+1.37 and -0.85 AUC on dev/ in one pass for one model, as much as bf16 did, so a one-pass check cannot tell
an exact engine from an inexact one; the restart mean is the steadier read of the same frames.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from matrack_rt.loader import ENGINES
from matrack_rt.calibration import CHECK_SETS, DRIFT_BOUND, engine_checks_path
from matrack_rt.graph_io import fp32_graph_of
from matrack_rt.eval.runner import report, run_dataset
from matrack_rt.eval.trackers import TrackerSpec
from matrack_rt.session import read_metadata
from matrack_rt.tracker import default_model_path

SET_DATASETS = {"dev": "otb", "synthetic": "synthetic"}


def drift_record(model_id: str, reference: dict[str, float], engines: dict[str, dict[str, float]],
                 command: str, restarts: int = 1) -> dict:
    """The checks file: AUCs in points, drift = engine - reference, rounded to 0.01."""
    return {
        "model_id": model_id, "reference": "onnxruntime fp32", "bound": DRIFT_BOUND, "command": command,
        "restarts": restarts,
        "date": time.strftime("%Y-%m-%d"),
        "engines": {e: {s: {"auc": round(a, 2), "reference_auc": round(reference[s], 2),
                            "drift": round(a - reference[s], 2)} for s, a in sets.items()}
                    for e, sets in engines.items()},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model", nargs="?", type=Path, help="graph 1 of the pair (default: the shipped model's fp32 graph)")
    ap.add_argument("--engines", required=True, help=f"comma-separated, of {', '.join(e for e in ENGINES if e != 'onnxruntime')}")
    ap.add_argument("--dev", default="../shared/data/real/dev", help="dev/ sequences (OTB layout)")
    ap.add_argument("--synthetic", default="data/synth_night_eval", help="synthetic night set (matrack-rt synth)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--restarts", type=int, default=1, help="runs per sequence from later start frames (1 = one pass)")
    ap.add_argument("--results", type=Path, default=Path("results/engine_drift"))
    ap.add_argument("--out", type=Path, help="default: <fp32 name>.engines.json beside the fp32 graph")
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    bad = [e for e in engines if e not in ENGINES or e == "onnxruntime"]
    if bad or not engines:
        ap.error(f"--engines: {bad or 'none'}; expected some of {[e for e in ENGINES if e != 'onnxruntime']}")
    if args.restarts < 1:
        ap.error(f"--restarts must be >= 1, got {args.restarts}")
    fp32 = fp32_graph_of(args.model or default_model_path())
    model_id = read_metadata(fp32).get("matrack_rt.model_id", "")
    roots = {"dev": args.dev, "synthetic": args.synthetic}
    for name in CHECK_SETS:
        if not Path(roots[name]).is_dir():
            ap.error(f"--{name}: no folder {roots[name]}")
    results = args.results / model_id
    auc: dict[str, dict[str, float]] = {}
    for engine in ["onnxruntime", *engines]:
        spec = TrackerSpec("matrack", str(fp32), engine, engine=engine)
        for name in CHECK_SETS:
            ds = SET_DATASETS[name]
            out = run_dataset(spec, ds, roots[name], results, workers=args.workers, progress=False,
                              restarts=args.restarts)
            scores = report(results, ds, roots[name], trackers=[out.name], restarts=args.restarts)
            auc.setdefault(engine, {})[name] = 100 * scores[out.name]["auc"]
            print(f"{engine:<14} {name:<10} AUC {auc[engine][name]:.2f}", flush=True)
    command = "python benchmarks/engine_drift.py " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    record = drift_record(model_id, auc["onnxruntime"], {e: auc[e] for e in engines}, command, args.restarts)
    dst = args.out or engine_checks_path(fp32)
    tmp = dst.with_name(dst.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    tmp.replace(dst)
    for e, sets in record["engines"].items():
        print(f"{e}: " + ", ".join(f"{s} {v['drift']:+.2f}" for s, v in sets.items()) + f" (bound {DRIFT_BOUND:g})")
    print(f"wrote {dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
