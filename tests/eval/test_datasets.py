from pathlib import Path

import cv2
import numpy as np
import pytest

from matrack_rt.errors import DatasetError
from matrack_rt.eval.datasets import load_dataset, polygon_to_box


def _frames(folder: Path, n: int, name="{:05d}.jpg"):
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / name.format(i + 1)), np.zeros((8, 8, 3), np.uint8))


def _write(path: Path, rows, sep=","):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(sep.join(str(v) for v in r) for r in rows) + "\n")


def make_uavdark(root):
    for name in ("seqA", "seqB"):
        _frames(root / "data_seq" / name, 3)
        _write(root / "anno" / f"{name}.txt", [[1, 2, 3, 4], ["NaN", "NaN", "NaN", "NaN"], [2, 3, 4, 5]])


def make_otb(root, sep="\t"):
    _frames(root / "Walk" / "img", 4, "{:04d}.jpg")
    _write(root / "Walk" / "groundtruth_rect.txt", [[1, 2, 3, 4]] * 3, sep)  # OTB ships extra frames


def make_vot(root):
    _frames(root / "ball" / "color", 2, "{:08d}.jpg")
    _write(root / "ball" / "groundtruth.txt", [[1, 1, 5, 1, 5, 4, 1, 4], [0, 0, 2, 0, 2, 2, 0, 2]])


def make_lasot(root):
    seq = root / "cat" / "cat-1"
    _frames(seq / "img", 3, "{:08d}.jpg")
    _write(seq / "groundtruth.txt", [[1, 2, 3, 4]] * 3)
    _write(seq / "full_occlusion.txt", [[0, 1, 0]])
    _write(seq / "out_of_view.txt", [[0, 0, 1]])


def make_got10k(root):
    seq = root / "GOT-10k_Val_000001"
    _frames(seq, 3, "{:08d}.jpg")
    _write(seq / "groundtruth.txt", [[1, 2, 3, 4]] * 3)
    (seq / "absence.label").write_text("0\n1\n0\n")


def make_trackingnet(root):
    _frames(root / "TRAIN_0" / "frames" / "vid", 11, "{}.jpg")
    for i in range(11):
        (root / "TRAIN_0" / "frames" / "vid" / f"{i + 1}.jpg").rename(root / "TRAIN_0" / "frames" / "vid" / f"{i}.jpg")
    _write(root / "TRAIN_0" / "anno" / "vid.txt", [[1, 2, 3, 4]] * 11)


@pytest.mark.parametrize(
    "name, maker, n_seq, n_frames, visible",
    [
        ("uavdark135", make_uavdark, 2, 3, [True, False, True]),
        ("nat2021", make_uavdark, 2, 3, [True, False, True]),
        ("darktrack2021", make_uavdark, 2, 3, [True, False, True]),
        ("otb", make_otb, 1, 3, [True, True, True]),
        ("vot", make_vot, 1, 2, [True, True]),
        ("lasot", make_lasot, 1, 3, [True, False, False]),
        ("got10k", make_got10k, 1, 3, [True, False, True]),
        ("trackingnet", make_trackingnet, 1, 11, [True] * 11),
    ],
)
def test_readers(tmp_path, name, maker, n_seq, n_frames, visible):
    maker(tmp_path)
    seqs = load_dataset(name, tmp_path)
    assert len(seqs) == n_seq
    s = seqs[0]
    assert len(s.frames) == n_frames and s.ground_truth.shape == (n_frames, 4)
    assert s.visible.tolist() == visible
    assert all(Path(f).is_file() for f in s.frames)


def test_trackingnet_frames_in_numeric_order(tmp_path):
    make_trackingnet(tmp_path)
    frames = load_dataset("trackingnet", tmp_path)[0].frames
    assert [Path(f).stem for f in frames] == [str(i) for i in range(11)]


def test_otb_comma_separated_and_single_sequence_root(tmp_path):
    make_otb(tmp_path, ",")
    assert load_dataset("otb", tmp_path / "Walk")[0].name == "Walk"


def test_vot_polygons_become_axis_aligned_boxes():
    np.testing.assert_allclose(polygon_to_box(np.array([[1, 1, 5, 1, 5, 4, 1, 4.0]])), [[1, 1, 4, 3]])


@pytest.mark.parametrize(
    "name, prepare, message",
    [
        ("uavdark135", lambda r: None, "data_seq"),
        ("uavdark135", lambda r: (r / "data_seq" / "a").mkdir(parents=True) or (r / "anno").mkdir(), "no annotation file"),
        ("otb", lambda r: None, "not an OTB folder"),
        ("lasot", lambda r: None, "not a LaSOT folder"),
        ("got10k", lambda r: None, "not a GOT-10k"),
        ("vot", lambda r: None, "not a VOT folder"),
        ("mot17", lambda r: None, "unknown dataset"),
    ],
)
def test_folder_that_does_not_match_says_what_was_expected(tmp_path, name, prepare, message):
    prepare(tmp_path)
    with pytest.raises(DatasetError, match=message):
        load_dataset(name, tmp_path)


def test_frame_count_mismatch_and_bad_numbers(tmp_path):
    make_uavdark(tmp_path)
    _write(tmp_path / "anno" / "seqA.txt", [[1, 2, 3, 4]] * 2)
    with pytest.raises(DatasetError, match="3 frames but 2"):
        load_dataset("uavdark135", tmp_path)
    _write(tmp_path / "anno" / "seqA.txt", [[1, 2, 3, "x"]] * 3)
    with pytest.raises(DatasetError, match="expected numbers"):
        load_dataset("uavdark135", tmp_path)


def test_sequence_filter(tmp_path):
    make_uavdark(tmp_path)
    assert [s.name for s in load_dataset("uavdark135", tmp_path, ["seqB"])] == ["seqB"]
    with pytest.raises(DatasetError, match="not found"):
        load_dataset("uavdark135", tmp_path, ["seqZ"])


def _seq(n, invisible=()):
    from matrack_rt.eval.datasets import Sequence

    gt = np.tile([10.0, 20.0, 30.0, 40.0], (n, 1)) + np.arange(n)[:, None]
    vis = np.ones(n, bool)
    vis[list(invisible)] = False
    return Sequence("s", [f"f{i}.jpg" for i in range(n)], gt, vis)


@pytest.mark.parametrize("n, restarts, invisible, starts", [
    (11, 1, (), None),              # OPE: the sequence itself
    (11, 3, (), [0, 2, 5]),         # evenly over the first half: 0, 2.5 -> 2, 5
    (11, 6, (), [0, 1, 2, 3, 4, 5]),
    (11, 3, (2, 3), [0, 4, 5]),     # a start on an invisible frame moves to the next valid one
    (11, 3, (0,), [1, 2, 5]),       # even the first, when the first frame has no box
    (3, 5, (), [0, 1]),             # duplicates after rounding are dropped
    (4, 3, (1, 2, 3), [0]),         # no valid frame after the nominal starts: those runs are left out
])
def test_restart_segments_start_where_expected(n, restarts, invisible, starts):
    from matrack_rt.eval.datasets import restart_segments

    seq = _seq(n, invisible)
    segs = restart_segments(seq, restarts)
    if starts is None:
        assert segs == [seq]
        return
    assert [s.name for s in segs] == [f"s@{k}" for k in starts]
    for seg, k in zip(segs, starts):
        assert seg.frames == seq.frames[k:]  # runs to the end of the sequence
        np.testing.assert_array_equal(seg.ground_truth, seq.ground_truth[k:])
        assert seg.valid_mask()[0]  # every run starts on a frame with a box


@pytest.mark.parametrize("restarts, fraction", [(0, 0.5), (-2, 0.5), (2.5, 0.5), (3, 1.0), (3, -0.1)])
def test_restart_segments_reject_bad_arguments(restarts, fraction):
    from matrack_rt.eval.datasets import restart_segments

    with pytest.raises(DatasetError, match="restarts|max_start_fraction"):
        restart_segments(_seq(5), restarts, fraction)
