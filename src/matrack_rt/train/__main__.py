"""``python -m matrack_rt.train CONFIG [--max-steps N]``: what ``matrack-rt train`` runs (torchrun-friendly).

``python -m matrack_rt.train --compact SRC DST`` writes a small resumable copy of a checkpoint
(fp16 weights, stage and step), for ``resume_from`` in a later run; ``--depth N`` keeps only the first
N O-ViT blocks (a start for fine-tuning a shallower model).
"""

import argparse

from .trainer import TrainConfig, compact_checkpoint, train


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m matrack_rt.train")
    ap.add_argument("config", nargs="?", help="training config (TOML)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (resumable)")
    ap.add_argument("--compact", nargs=2, metavar=("SRC", "DST"), help="write a compact resumable checkpoint")
    ap.add_argument("--depth", type=int, help="with --compact: keep only the first N O-ViT blocks")
    args = ap.parse_args(argv)
    if args.depth is not None and not args.compact:
        ap.error("--depth goes with --compact SRC DST")
    if args.compact:
        print(compact_checkpoint(*args.compact, depth=args.depth))
    elif args.config:
        print(train(TrainConfig.load(args.config), max_steps=args.max_steps))
    else:
        ap.error("give a CONFIG, or --compact SRC DST")


if __name__ == "__main__":
    main()
