"""Night versions of real sequences: every frame through the low-light model, one seeded set of
night conditions per sequence, written in the UAVDark135 layout (``data_seq/`` + ``anno/``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError
from ..lowlight import apply_low_light, sample_low_light
from .datasets import Sequence


def darken_sequences(seqs: list[Sequence], out: str | Path, seed: int = 0, strength: float = 1.0) -> list[str]:
    out = Path(out)
    names = []
    for k, seq in enumerate(seqs):
        rng = np.random.default_rng([seed, k])
        params = sample_low_light(rng, strength)
        img_dir = out / "data_seq" / seq.name
        img_dir.mkdir(parents=True, exist_ok=True)
        for i, path in enumerate(seq.frames, 1):
            frame = cv2.imread(path, cv2.IMREAD_COLOR)
            if frame is None:
                raise DatasetError(f"cannot read frame {path}")
            cv2.imwrite(str(img_dir / f"{i:05d}.jpg"), apply_low_light(frame, params, rng), [cv2.IMWRITE_JPEG_QUALITY, 95])
        (out / "anno").mkdir(parents=True, exist_ok=True)
        rows = [",".join("NaN" if not np.isfinite(v) else f"{v:.2f}" for v in b) for b in seq.ground_truth]
        (out / "anno" / f"{seq.name}.txt").write_text("\n".join(rows) + "\n")
        names.append(seq.name)
    return names
