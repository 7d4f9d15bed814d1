"""``python -m matrack_rt.train CONFIG [--max-steps N]``: what ``matrack-rt train`` runs (torchrun-friendly)."""

import argparse

from .trainer import TrainConfig, train


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m matrack_rt.train")
    ap.add_argument("config", help="training config (TOML)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (resumable)")
    args = ap.parse_args(argv)
    print(train(TrainConfig.load(args.config), max_steps=args.max_steps))


if __name__ == "__main__":
    main()
