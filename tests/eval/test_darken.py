import cv2
import numpy as np

from matrack_rt.cli import main
from matrack_rt.eval.datasets import load_dataset


def test_darken_an_otb_sequence(tmp_path, rng):
    src = tmp_path / "day" / "Walk"
    (src / "img").mkdir(parents=True)
    for i in range(4):
        cv2.imwrite(str(src / "img" / f"{i + 1:04d}.jpg"), (rng.random((40, 60, 3)) * 100 + 120).astype(np.uint8))
    (src / "groundtruth_rect.txt").write_text("\n".join(["5\t6\t10\t12"] * 4) + "\n")
    assert main(["darken", str(tmp_path / "night"), "--dataset", "otb", "--root", str(tmp_path / "day"), "--seed", "3"]) == 0
    (day,) = load_dataset("otb", tmp_path / "day")
    (night,) = load_dataset("uavdark135", tmp_path / "night")
    np.testing.assert_allclose(night.ground_truth, day.ground_truth)
    d, n = cv2.imread(day.frames[0]), cv2.imread(night.frames[0])
    assert n.shape == d.shape and n.mean() < 0.6 * d.mean()
