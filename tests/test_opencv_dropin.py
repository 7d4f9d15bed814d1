"""The tracker drops into OpenCV's own tracker sample loop (opencv-doc examples/python/tracker.py),
run headless: init with a selectROI-style int tuple, ``ok, newbox = update(image)``,
``cv.rectangle(image, newbox, colour)``. cv2.TrackerMIL runs the same loop beside it."""

import cv2 as cv
import numpy as np
import pytest

from matrack_rt import Tracker
from matrack_rt.synth import SceneConfig, make_sequence


def sample_loop(tracker, frames, bbox):
    """The sample's loop body, unchanged apart from imshow/waitKey (headless)."""
    image = frames[0]
    tracker.init(image, bbox)
    results = []
    for image in frames[1:]:
        image = image.copy()
        ok, newbox = tracker.update(image)
        if ok:
            cv.rectangle(image, newbox, (200, 0, 0))
        results.append((ok, newbox, image))
    return results


@pytest.fixture(scope="module")
def clip():
    seq = make_sequence(1_000_123, 12, SceneConfig(width=320, height=240, backgrounds="procedural"))
    x, y, w, h = seq.boxes[0]
    return seq.frames, (int(x), int(y), max(int(w), 4), max(int(h), 4))  # what selectROI returns


@pytest.mark.parametrize("make", [Tracker, cv.TrackerMIL.create], ids=["matrack", "TrackerMIL"])
def test_opencv_sample_loop_runs_unchanged(clip, make):
    frames, bbox = clip
    results = sample_loop(make(), frames, bbox)  # Tracker(): the shipped model
    assert len(results) == len(frames) - 1
    for ok, newbox, image in results:
        assert isinstance(ok, bool)
        assert isinstance(newbox, tuple) and len(newbox) == 4
        assert all(type(v) is int for v in newbox)  # what cv.rectangle(image, rect, colour) parses
    drawn = [img for ok, _, img in results if ok]
    assert drawn, "no frame was drawn on"
    # the rectangle really landed in the image: the sample's colour is there
    assert any((img == (200, 0, 0)).all(axis=2).any() for img in drawn)


def test_update_box_is_the_rounded_track_box(micro_export, clip):
    _, g1 = micro_export
    frames, bbox = clip
    a, b = Tracker(g1), Tracker(g1)
    a.init(frames[0], bbox)
    b.init(frames[0], bbox)
    for f in frames[1:5]:
        r = a.track(f)
        ok, rect = b.update(f)
        assert ok == r.ok and rect == tuple(int(round(v)) for v in r.box)
        assert np.allclose(rect, r.box, atol=0.5)
