"""``python -m matrack_rt.train CONFIG [--max-steps N]``: what ``matrack-rt train`` runs (torchrun-friendly).

``python -m matrack_rt.train --compact SRC DST`` writes a small resumable copy of a checkpoint
(fp16 weights, stage and step), for ``resume_from`` in a later run; ``--depth N`` keeps only the first
N O-ViT blocks (a start for fine-tuning a shallower model); ``--mlp-hidden N`` and ``--head-channels
A,B,C,D`` prune the MLPs and the head to those widths (a start for fine-tuning a narrower one);
``--search-size N [--search-factor F]`` moves the weights to another search crop (a faster graph 1).
``python -m matrack_rt.train --average SRC SRC [...] --out DST`` writes the uniform average of the weights of
checkpoints of one model, as a compact.
"""

import argparse

from .trainer import TrainConfig, average_checkpoints, compact_checkpoint, train


def _channels(text: str) -> tuple[int, ...]:
    try:
        channels = tuple(int(c) for c in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected four comma-separated ints, e.g. 48,32,16,8, got {text!r}") from None
    if len(channels) != 4:
        raise argparse.ArgumentTypeError(f"expected four comma-separated ints, e.g. 48,32,16,8, got {text!r}")
    return channels


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m matrack_rt.train")
    ap.add_argument("config", nargs="?", help="training config (TOML)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (resumable)")
    ap.add_argument("--compact", nargs=2, metavar=("SRC", "DST"), help="write a compact resumable checkpoint")
    ap.add_argument("--average", nargs="+", metavar="SRC", help="average these checkpoints' weights into --out")
    ap.add_argument("--out", help="with --average: the compact checkpoint to write")
    ap.add_argument("--depth", type=int, help="with --compact: keep only the first N O-ViT blocks")
    ap.add_argument("--mlp-hidden", type=int, help="with --compact: narrow every block's MLP to N hidden units")
    ap.add_argument("--head-channels", type=_channels, help="with --compact: narrow the head's branches to A,B,C,D")
    ap.add_argument("--search-size", type=int, help="with --compact: another search crop side (px, multiple of 16)")
    ap.add_argument("--search-factor", type=float, help="with --compact: another search context factor")
    args = ap.parse_args(argv)
    shaping = {"depth": args.depth, "mlp_hidden": args.mlp_hidden, "head_channels": args.head_channels,
               "search_size": args.search_size, "search_factor": args.search_factor}
    if any(v is not None for v in shaping.values()) and not args.compact:
        ap.error("--depth, --mlp-hidden, --head-channels, --search-size and --search-factor go with --compact SRC DST")
    if args.average is not None and (not args.out or args.compact):
        ap.error("--average SRC SRC [...] needs --out DST (and no --compact)")
    if args.average is not None:
        print(average_checkpoints(args.average, args.out))
    elif args.compact:
        print(compact_checkpoint(*args.compact, **shaping))
    elif args.config:
        print(train(TrainConfig.load(args.config), max_steps=args.max_steps))
    else:
        ap.error("give a CONFIG, or --compact SRC DST")


if __name__ == "__main__":
    main()
