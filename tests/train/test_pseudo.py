"""Pseudo-labelling: the forward-backward check, start boxes from motion, and the whole-or-nothing writer."""

import cv2
import numpy as np
import pytest

from matrack_rt.errors import DatasetError
from matrack_rt.eval.datasets import load_dataset
from matrack_rt.train.pseudo import (
    PseudoLabelConfig, forward_backward_ok, moving_boxes, pseudo_label_videos, pseudo_tracks,
)

BOX = np.array([10.0, 10.0, 20.0, 20.0])


@pytest.mark.parametrize("shift_first, shift_rest, ok", [
    (0, 0, True),        # the backward track retraces the forward one
    (2, 2, True),        # a 2 px offset on a 20 px box: IoU 0.82
    (0, 12, False),      # the backward track is elsewhere for most frames (median fails)
    (12, 0, False),      # it ends elsewhere at the first frame
])
def test_forward_backward_check(shift_first, shift_rest, ok):
    forward = np.tile(BOX, (9, 1))
    backward = forward.copy()
    backward[0, 0] += shift_first
    backward[1:, 0] += shift_rest
    assert forward_backward_ok(forward, backward, 0.6) is ok


def test_forward_backward_check_refuses_mismatched_tracks():
    with pytest.raises(ValueError, match="tracks must be"):
        forward_backward_ok(np.zeros((5, 4)), np.zeros((4, 4)), 0.5)


def test_moving_boxes_finds_the_largest_blobs_inside_the_frame():
    mask = np.zeros((100, 120), np.uint8)
    mask[20:40, 30:60] = 255   # 30 x 20, the largest
    mask[60:70, 80:90] = 255   # 10 x 10
    mask[0:30, 0:10] = 255     # touches the border: dropped
    boxes = moving_boxes(mask, min_area=50, limit=5)
    assert len(boxes) == 2
    x, y, w, h = boxes[0]
    assert abs(x - 28) <= 3 and abs(y - 18) <= 3 and abs(w - 34) <= 5 and abs(h - 24) <= 5  # dilated a little
    assert moving_boxes(mask, min_area=50, limit=1) == boxes[:1]


def _clip(n=50, seed=0):
    """A textured square moving right on a noisy still background."""
    rng = np.random.default_rng(seed)
    bg = rng.integers(0, 80, (120, 160, 3)).astype(np.uint8)
    patch = rng.integers(150, 255, (16, 16, 3)).astype(np.uint8)
    frames, boxes = [], []
    for i in range(n):
        f = bg.copy()
        x = 20 + 2 * i
        f[50:66, x:x + 16] = patch
        frames.append(f)
        boxes.append((x, 50, 16, 16))
    return frames, np.array(boxes, np.float64)


def _write_clip(path, frames):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (frames[0].shape[1], frames[0].shape[0]))
    for f in frames:
        w.write(f)
    w.release()
    return path


class TruthTracker:
    """A teacher that answers the true box: it knows the clip (forward or reversed)."""

    def __init__(self, frames, boxes):
        self.lookup = {f.tobytes(): b for f, b in zip(frames, boxes)}

    def init(self, frame, box):
        pass

    def track(self, frame):
        return tuple(self.lookup[frame.tobytes()])


class StuckTracker:
    """A teacher that never moves: it passes the forward-backward check (both tracks stand still) and
    is caught because its last box no longer covers the moving object."""

    def init(self, frame, box):
        self.box = tuple(box)

    def track(self, frame):
        return self.box


CFG = PseudoLabelConfig(length=20, stride=20, warmup=10, min_area=50)


def test_a_faithful_teacher_yields_tracks_a_stuck_one_none():
    frames, boxes = _clip()
    tracks = pseudo_tracks(frames, lambda: TruthTracker(frames, boxes), CFG)
    assert [s for s, _ in tracks] == [10, 30]
    start, got = tracks[0]
    assert np.abs(got[1:] - boxes[start + 1:start + 20]).max() == 0  # the teacher's boxes, as they came
    assert pseudo_tracks(frames, StuckTracker, CFG) == []


def test_written_sequences_read_back_as_otb(tmp_path):
    frames, boxes = _clip()
    video = _write_clip(tmp_path / "clip.avi", frames)
    out = tmp_path / "pseudo"
    # the decoded frames differ from the written ones (JPEG), so the truth teacher keys on the decoded clip
    from matrack_rt.train.pseudo import read_video
    decoded = read_video(video)
    names = pseudo_label_videos(out, [video], lambda: TruthTracker(decoded, boxes), CFG)
    seqs = load_dataset("otb", out)
    assert [s.name for s in seqs] == sorted(names) and len(seqs) == 2
    # frame 1's box is the motion blob it started from; the teacher's boxes follow, 1-based as OTB's
    assert len(seqs[0].frames) == 20 and np.allclose(seqs[0].ground_truth[1:], boxes[11:30] + [1, 1, 0, 0])


def test_nothing_is_written_when_no_track_passes_or_the_input_is_bad(tmp_path):
    frames, _ = _clip()
    video = _write_clip(tmp_path / "clip.avi", frames)
    out = tmp_path / "pseudo"
    with pytest.raises(DatasetError, match="no track passed"):
        pseudo_label_videos(out, [video], StuckTracker, CFG)
    with pytest.raises(DatasetError, match="video not found: .*missing.avi"):
        pseudo_label_videos(out, [video, tmp_path / "missing.avi"], StuckTracker, CFG)
    (tmp_path / "junk.avi").write_bytes(b"not a video")
    with pytest.raises(DatasetError, match="junk.avi: no readable video frames"):
        pseudo_label_videos(out, [tmp_path / "junk.avi"], StuckTracker, CFG)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.avi", "junk.avi"]  # no output, no .part-* left
    out.mkdir()
    with pytest.raises(DatasetError, match="exists"):
        pseudo_label_videos(out, [video], StuckTracker, CFG)


@pytest.mark.parametrize("field, value", [("length", 1), ("stride", 0), ("min_iou", 0.0), ("min_iou", 1.5),
                                          ("per_start", True), ("min_foreground", 0.0)])
def test_pseudo_label_config_is_checked(field, value):
    with pytest.raises(DatasetError, match=field):
        PseudoLabelConfig(**{field: value})
