#!/usr/bin/env python
"""Export a MATrack model into the runtime's two ONNX graphs.

    python export/export_onnx.py --config NAME (--checkpoint PATH | --random-init --seed N) --out DIR
                                 [--name FILE_STEM] [--opset 17] [--batch 1|dynamic] [--save-checkpoint] [--lost-threshold T]
                                 [--lost-search GROWTH,MAX_SCALE,DELAY]
                                 [--update-band LOW,HIGH] [--window-power G] [--motion-lead L]
                                 [--scale-penalty K] [--size-lr R]

Writes DIR/<stem>.onnx (graph 1: backbone + head) and DIR/<stem>.ntc.onnx (graph 2: NTC); <stem>
defaults to matrack_<config>. With --save-checkpoint also DIR/<stem>.pt, the checkpoint exported from.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import onnx


def main(argv: list[str] | None = None) -> int:
    from matrack_rt.config import CONFIGS
    from matrack_rt.errors import ConfigError
    from matrack_rt.model import build_model, load_checkpoint, save_checkpoint
    from matrack_rt.model.export import BATCHES, DEFAULT_OPSET, export_graphs, set_metadata
    from matrack_rt.session import LostSearch, check_runtime_setting

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=sorted(CONFIGS), help="named configuration (checked against the checkpoint)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=Path, help="checkpoint with a config dict and a state_dict")
    src.add_argument("--random-init", action="store_true", help="export a randomly initialized model")
    ap.add_argument("--seed", type=int, default=0, help="seed for --random-init")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--name", help="file stem (default matrack_<config>)")
    ap.add_argument("--opset", type=int, default=DEFAULT_OPSET, help="ONNX opset, 17..20")
    ap.add_argument("--batch", choices=BATCHES, default="1",
                    help="graphs' batch axis: 1, or dynamic (MultiTracker runs every target in one call)")
    ap.add_argument("--save-checkpoint", action="store_true", help="also write the checkpoint exported from")
    ap.add_argument("--lost-threshold", type=float, help="recommended lost-target score threshold to store")
    ap.add_argument("--lost-search", help="recommended lost-target search to store: "
                                          "GROWTH,MAX_SCALE,DELAY[,REACQUIRE[,SCAN[,COAST]]] (matrack_rt.LostSearch)")
    ap.add_argument("--update-band", help="NTC update band LOW,HIGH the graphs recommend (default: the config's)")
    ap.add_argument("--window-power", type=float,
                    help="power of the Hanning window the graphs recommend (default: not stored = 1, OSTrack's)")
    ap.add_argument("--motion-lead", type=float,
                    help="frames of velocity the search region leads a tracked box by, in [0, 2] (default: not stored = 0)")
    ap.add_argument("--scale-penalty", type=float,
                    help="SiamRPN's size-change penalty k ranking the peak, in [0, 1] (default: not stored = 0)")
    ap.add_argument("--size-lr", type=float,
                    help="SiamRPN's size smoothing rate, in [0, 1] (default: not stored = 0, the peak's own size)")
    args = ap.parse_args(argv)

    if args.checkpoint:
        model = load_checkpoint(args.checkpoint)
        if args.config and model.config.name != args.config:
            ap.error(f"--config {args.config} but the checkpoint holds configuration {model.config.name!r}")
    else:
        if not args.config:
            ap.error("--random-init needs --config")
        model = build_model(args.config, seed=args.seed).eval()
    if args.update_band:
        import dataclasses

        try:
            low, high = (float(v) for v in args.update_band.split(","))
            model.config = dataclasses.replace(model.config, update_low=low, update_high=high)
        except (ValueError, ConfigError) as exc:
            ap.error(f"--update-band {args.update_band!r}: expected LOW,HIGH with 0 <= LOW < HIGH <= 1 ({exc})")
    extra = {}
    if args.lost_threshold is not None:
        if not 0 <= args.lost_threshold < 1:
            ap.error(f"--lost-threshold must be in [0, 1), got {args.lost_threshold}")
        extra["matrack_rt.lost_threshold"] = repr(float(args.lost_threshold))
    for key in ("window_power", "motion_lead", "scale_penalty", "size_lr"):
        if getattr(args, key) is not None:
            try:
                extra[f"matrack_rt.{key}"] = repr(check_runtime_setting(key, getattr(args, key)))
            except ConfigError as exc:
                ap.error(f"--{key.replace('_', '-')}: {exc}")
    if args.lost_search:
        try:
            extra.update(LostSearch.parse(args.lost_search).to_props())
        except ConfigError as exc:
            ap.error(f"--lost-search: {exc}")
    stem = args.name or f"matrack_{model.config.name}"
    g1, g2 = export_graphs(model, args.out / f"{stem}.onnx", opset=args.opset, batch=args.batch)
    if extra:
        for path in (g1, g2):
            proto = onnx.load(str(path))
            set_metadata(proto, extra)
            onnx.save(proto, str(path))
    if args.save_checkpoint:
        save_checkpoint(args.out / f"{stem}.pt", model)
    for path in (g1, g2):
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
