#!/usr/bin/env python
"""Pack what a GPU training stage needs into one folder under 64 MiB (the device machine reaches
no network and takes at most 64 MiB of files along):

    python training/pack_gpu_data.py gpu_data [--sequences ../shared/data/real/train] [--extra data/extra]

Writes gpu_data/real_train (OTB layout, frames re-encoded at <= 320 px, boxes scaled the same way),
gpu_data/extra (stamps as they are, backgrounds at <= 320 px) and gpu_data/weights (the checked
MobileNetV2 file). ``training/gpu_train.sh`` trains from it.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from matrack_rt.eval.datasets import read_boxes
from matrack_rt.weights import default_weights_path, verify_weights

LIMIT = 64 * 2**20


def shrink(img: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    s = min(1.0, max_side / max(img.shape[:2]))
    return (cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1 else img), s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--sequences", type=Path, default=Path("../shared/data/real/train"))
    ap.add_argument("--extra", type=Path, default=Path("data/extra"))
    ap.add_argument("--max-side", type=int, default=320)
    ap.add_argument("--quality", type=int, default=55)
    args = ap.parse_args(argv)
    if args.out.exists():
        sys.exit(f"{args.out} exists; remove it first")
    weights = verify_weights(default_weights_path("mobilenet_v2"), "mobilenet_v2")
    jpg = [cv2.IMWRITE_JPEG_QUALITY, args.quality]
    for seq in sorted(p for p in args.sequences.iterdir() if (p / "img").is_dir()):
        dst = args.out / "real_train" / seq.name / "img"
        dst.mkdir(parents=True)
        boxes = read_boxes(seq / "groundtruth_rect.txt")
        scale = 1.0
        for f in sorted((seq / "img").iterdir()):
            img, scale = shrink(cv2.imread(str(f)), args.max_side)
            cv2.imwrite(str(dst / (f.stem + ".jpg")), img, jpg)
        # 1-based OTB boxes: x' = (x - 1) s + 1, w' = w s; out-of-view 0,0,0,0 rows stay zero
        out = np.where(boxes[:, 2:3] > 0, np.concatenate([(boxes[:, :2] - 1) * scale + 1, boxes[:, 2:] * scale], 1), 0)
        np.savetxt(dst.parent / "groundtruth_rect.txt", out, fmt="%.2f", delimiter=",")
    shutil.copytree(args.extra / "stamps", args.out / "extra" / "stamps")
    (args.out / "extra" / "backgrounds").mkdir(parents=True)
    for f in sorted((args.extra / "backgrounds").glob("*.jpg")):
        cv2.imwrite(str(args.out / "extra" / "backgrounds" / f.name), shrink(cv2.imread(str(f)), args.max_side)[0], jpg)
    (args.out / "weights").mkdir()
    shutil.copy2(weights, args.out / "weights" / weights.name)
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(f"{args.out}: {size / 2**20:.1f} MiB")
    if size > LIMIT:
        sys.exit(f"{args.out} is {size / 2**20:.1f} MiB, over the 64 MiB the device takes; lower --max-side/--quality")
    return 0


if __name__ == "__main__":
    sys.exit(main())
