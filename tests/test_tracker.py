import dataclasses
import threading

import numpy as np
import pytest

from fakes import ScriptedBackend
from matrack_rt import (
    BoxTypeError, ConfigError, LostSearch, FrameTypeError, InvalidBoxError, InvalidFrameError, MATrackError,
    NotInitializedError, OnnxModel, Tracker, TrackResult,
)

CENTER = (2, 2)  # with offset 0.5 -> crop centre (2.5 / 4) = 0.625 of the crop


def frame(rng, h=120, w=160, c=3):
    shape = (h, w) if c is None else (h, w, c)
    return (rng.random(shape) * 255).astype(np.uint8)


def test_track_before_init_raises():
    t = Tracker(ScriptedBackend([(0.9, CENTER, (0.1, 0.1), 0.9)]))
    with pytest.raises(NotInitializedError):
        t.track(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(MATrackError):
        t.update(np.zeros((10, 10, 3), np.uint8))


BAD_FRAMES = [
    (None, FrameTypeError, "numpy array"),
    ([[1, 2, 3]], FrameTypeError, "numpy array"),
    ("frame.jpg", FrameTypeError, "numpy array"),
    (np.zeros((0, 10, 3), np.uint8), InvalidFrameError, "empty"),
    (np.zeros((10,), np.uint8), InvalidFrameError, "shape"),
    (np.zeros((10, 10, 5), np.uint8), InvalidFrameError, "shape"),
    (np.zeros((10, 10, 3), np.float32), FrameTypeError, "uint8"),
    (np.zeros((10, 10, 3), np.uint16), FrameTypeError, "uint8"),
    (np.zeros((50, 50, 3), np.uint8), InvalidFrameError, "size changed"),
]


@pytest.mark.parametrize("bad, exc, message", BAD_FRAMES)
def test_bad_frames_raise_and_leave_state_intact(bad, exc, message, rng):
    script = [(0.9, CENTER, (0.2, 0.2), 0.9)]
    good = frame(rng)
    t, ref = Tracker(ScriptedBackend(script)), Tracker(ScriptedBackend(script))
    for tr in (t, ref):
        tr.init(good, (60, 40, 20, 20))
        tr.track(good)
    with pytest.raises(exc, match=message) as info:
        t.track(bad)
    assert isinstance(info.value, MATrackError)
    assert isinstance(info.value, (ValueError, TypeError))
    assert t.track(good) == ref.track(good)  # as if the bad call never happened


BAD_BOXES = [
    ((10, 10, 0, 5), InvalidBoxError, "> 0"),
    ((10, 10, -3, 5), InvalidBoxError, "> 0"),
    ((10, 10, float("nan"), 5), InvalidBoxError, "finite"),
    ((10, 10, float("inf"), 5), InvalidBoxError, "finite"),
    ((10, 10, 5), InvalidBoxError, "4 values"),
    ((10, 10, 5, 5, 1), InvalidBoxError, "4 values"),
    ("10,10,5,5", BoxTypeError, "sequence"),
    (None, BoxTypeError, "sequence"),
    (42, BoxTypeError, "sequence"),
    (("a", 1, 2, 3), BoxTypeError, "numbers"),
    ((500, 10, 5, 5), InvalidBoxError, "outside"),
    ((-50, 10, 20, 5), InvalidBoxError, "outside"),
]


@pytest.mark.parametrize("box, exc, message", BAD_BOXES)
def test_bad_boxes_raise_and_keep_the_previous_target(box, exc, message, rng):
    script = [(0.9, CENTER, (0.2, 0.2), 0.9)]
    good = frame(rng)
    t, ref = Tracker(ScriptedBackend(script)), Tracker(ScriptedBackend(script))
    t.init(good, (60, 40, 20, 20))
    ref.init(good, (60, 40, 20, 20))
    with pytest.raises(exc, match=message):
        t.init(good, box)
    assert t.track(good) == ref.track(good)


@pytest.mark.parametrize("bad_first", [None, np.zeros((4, 4, 7), np.uint8)])
def test_bad_init_frame_leaves_tracker_uninitialized(bad_first):
    t = Tracker(ScriptedBackend([(0.9, CENTER, (0.2, 0.2), 0.9)]))
    with pytest.raises(MATrackError):
        t.init(bad_first, (1, 1, 2, 2))
    assert not t.initialized


@pytest.mark.parametrize("shape", [(120, 160), (120, 160, 1), (120, 160, 4)])
def test_gray_and_bgra_frames_are_converted(shape, rng):
    script = [(0.9, CENTER, (0.2, 0.2), 0.9)]
    raw = (rng.random(shape) * 255).astype(np.uint8)
    t = Tracker(ScriptedBackend(script))
    t.init(raw, (60, 40, 20, 20))
    r = t.track(raw)
    assert isinstance(r, TrackResult) and r.ok


def test_result_box_follows_the_peak_and_is_float(rng):
    # search crop: side = ceil(sqrt(20*20)*4) = 80 px centred at (70, 50) -> 64 px crop, scale 0.8
    t = Tracker(ScriptedBackend([(0.9, (1, 3), (0.25, 0.125), 0.9)]), hanning=False)
    f = frame(rng)
    t.init(f, (60, 40, 20, 20))
    r = t.track(f)
    side = 80.0
    cx = 70 - side / 2 + (3 + 0.5) / 4 * side
    cy = 50 - side / 2 + (1 + 0.5) / 4 * side
    w, h = 0.25 * side, 0.125 * side
    np.testing.assert_allclose(r.box, (cx - w / 2, cy - h / 2, w, h), atol=1e-9)
    assert all(isinstance(v, float) for v in r.box)
    ok, box = t.update(f)
    assert ok is True and box == tuple(round(v) for v in t.last_result.box)
    assert all(type(v) is int for v in box)


def first_box(backend, box, rng, stored: dict, **tracker_args) -> np.ndarray:
    """The box of the first tracked frame (the init frame again) with ``stored`` replacing metadata fields."""
    backend.metadata = dataclasses.replace(backend.metadata, **stored)
    t = Tracker(backend, **tracker_args)
    f = frame(rng)
    t.init(f, box)
    return t.track(f).box


@pytest.mark.parametrize("stored, given, expect_edge", [
    (1.0, None, False),  # OSTrack's window (4 cells): the edge peak weighs 0.9 * 0.31 = 0.28, the centre's 0.5 * 0.82
    (0.0, None, True),   # the model's metadata says no window: the stronger edge peak wins
    (1.0, 0.0, True),    # the argument overrides the metadata
    (0.0, 1.0, False),
])
def test_window_power_decides_between_an_edge_and_a_centre_peak(stored, given, expect_edge, rng):
    class TwoPeaks(ScriptedBackend):
        def run_graph1(self, template_tokens, search):
            out = super().run_graph1(template_tokens, search)
            out["score_map"][0, 0, 2, 2] = 0.5  # a weaker peak at the centre cell; the script's 0.9 at the edge
            out["size_map"][0, :, 2, 2] = (0.2, 0.2)
            return out

    box = first_box(TwoPeaks([(0.9, (2, 0), (0.2, 0.2), 0.9)]), (60, 40, 20, 20), rng, {"window_power": stored},
                    window_power=given)
    cx = box[0] + box[2] / 2  # region 80 px from x = 30: cell 0 -> 30 + 0.5 / 4 * 80, cell 2 -> 30 + 2.5 / 4 * 80
    assert cx == pytest.approx(40.0 if expect_edge else 80.0)


@pytest.mark.parametrize("stored, given, expect_big", [
    (0.0, None, True),    # no penalty (the default): the stronger peak of twice the size wins
    (0.0, 1.0, False),    # a penalty of k = 1 halves it (exp(-1) at twice the size): the same-size peak wins
    (1.0, None, False),   # the metadata's penalty
    (1.0, 0.0, True),     # the argument overrides it
])
def test_scale_penalty_prefers_the_peak_that_keeps_the_size(stored, given, expect_big, rng):
    class TwoSizes(ScriptedBackend):
        def run_graph1(self, template_tokens, search):
            out = super().run_graph1(template_tokens, search)
            out["score_map"][0, 0, 1, 1] = 0.6   # the last box's size (20 px in an 80 px region: 0.25)
            out["size_map"][0, :, 1, 1] = (0.25, 0.25)
            return out

    box = first_box(TwoSizes([(0.8, (2, 2), (0.5, 0.5), 0.9)]), (60, 40, 20, 20), rng, {"scale_penalty": stored},
                    hanning=False, scale_penalty=given)
    assert box[2] == pytest.approx(40.0 if expect_big else 20.0)


@pytest.mark.parametrize("size_lr, width", [
    (0.0, 40.0),                     # none: the peak's own size (twice the box)
    (0.5, 20.0 + 0.5 * 0.8 * 20.0),  # moved towards it by lr x penalty (1, no k) x score (0.8)
])
def test_size_lr_smooths_the_size_about_the_peaks_centre(size_lr, width, rng):
    box = first_box(ScriptedBackend([(0.8, (1, 1), (0.5, 0.5), 0.9)]), (60, 40, 20, 20), rng, {},
                    hanning=False, size_lr=size_lr)
    assert box[2] == pytest.approx(width) and box[3] == pytest.approx(width)
    assert box[0] + box[2] / 2 == pytest.approx(30 + 1.5 / 4 * 80)  # the centre is the peak's either way


@pytest.mark.parametrize("min_side, side", [(0, 20.0), (64, 64.0), (10, 20.0)])
def test_search_region_floor_from_the_metadata_decodes_in_the_wider_region(min_side, side, rng):
    # a 5 x 5 target: the region is ceil(5 * 4) = 20 px, or the metadata's floor when larger
    box = first_box(ScriptedBackend([(0.9, (1, 3), (0.25, 0.125), 0.9)]), (60, 40, 5, 5), rng,
                    {"search_min_side": min_side}, hanning=False)
    cx = 62.5 - side / 2 + (3 + 0.5) / 4 * side
    cy = 42.5 - side / 2 + (1 + 0.5) / 4 * side
    w, h = 0.25 * side, 0.125 * side
    np.testing.assert_allclose(box, (cx - w / 2, cy - h / 2, w, h), atol=1e-9)


@pytest.mark.parametrize("min_side, side", [(0, 10), (16, 16), (8, 10)])
def test_template_region_floor_from_the_metadata_sets_the_template_scale(min_side, side):
    # a 5 x 5 white target on black: the template region is ceil(5 * 2) = 10 px, or the floor when larger,
    # drawn into the fake's 32 px template, so the target spans 5 * 32 / side px of it
    backend = ScriptedBackend([(0.9, CENTER, (0.2, 0.2), 0.9)])
    backend.metadata = dataclasses.replace(backend.metadata, template_min_side=min_side)
    f = np.zeros((100, 140, 3), np.uint8)
    f[40:45, 60:65] = 255
    Tracker(backend).init(f, (60, 40, 5, 5))
    template = backend.candidates[0][0]  # init encodes the first crop as both templates
    columns = np.flatnonzero(template.max(axis=(0, 2)) > 127)
    assert abs(len(columns) - 5 * 32 / side) <= 1
    assert abs(columns.mean() - 15.5) <= 1  # centred


def test_lost_target_keeps_the_box_and_recovers(rng):
    present = (0.9, CENTER, (0.2, 0.2), 0.9)
    gone = (0.05, (0, 0), (0.5, 0.5), 0.9)  # flat, low map with its peak on clutter
    t = Tracker(ScriptedBackend([present, present, gone, gone, gone, present]), lost_threshold=0.2)
    f = frame(rng)
    t.init(f, (60, 40, 20, 20))
    r1 = t.track(f)
    r2 = t.track(f)
    assert r1.ok and r2.ok
    lost = [t.track(f) for _ in range(3)]
    assert all(not r.ok for r in lost)
    assert all(r.box == r2.box for r in lost)  # stays put instead of jumping to clutter
    assert not any(r.template_updated for r in lost)
    assert t.getTrackingScore() < 0.2
    assert t.track(f).ok


GONE = (0.05, (0, 0), (0.5, 0.5), 0.9)


@pytest.mark.parametrize("lost_search, n_lost, side", [
    (LostSearch(), 2, 80.0),            # hold still: the region of the last box
    (LostSearch(1.5, 3.0), 1, 120.0),   # 80 x 1.5
    (LostSearch(1.5, 3.0), 2, 180.0),   # 80 x 2.25
    (LostSearch(1.5, 3.0), 5, 240.0),   # capped at 80 x 3
    (LostSearch(1.5, 3.0, 2), 2, 80.0),   # the first 2 lost frames search where it was
    (LostSearch(1.5, 3.0, 2), 3, 120.0),  # then it widens
])
def test_lost_search_widens_the_region_and_decodes_in_it(lost_search, n_lost, side, rng):
    found = (0.9, (1, 3), (0.25, 0.125), 0.9)
    t = Tracker(ScriptedBackend([GONE] * n_lost + [found]), hanning=False, lost_threshold=0.2,
                lost_search=lost_search)
    f = frame(rng, h=240, w=320)  # room for the widest region's box unclipped
    t.init(f, (60, 40, 20, 20))
    lost = [t.track(f) for _ in range(n_lost)]
    assert not any(r.ok for r in lost) and all(r.box == (60, 40, 20, 20) for r in lost)
    r = t.track(f)  # found again in the widened region, centred on the last box (70, 50)
    cx = 70 - side / 2 + (3 + 0.5) / 4 * side
    cy = 50 - side / 2 + (1 + 0.5) / 4 * side
    w, h = 0.25 * side, 0.125 * side
    assert r.ok
    np.testing.assert_allclose(r.box, (cx - w / 2, cy - h / 2, w, h), atol=1e-9)


@pytest.mark.parametrize("reacquire, delay, peak, n_lost, ok", [
    (0.0, 0, 0.25, 1, True),    # no re-acquire score: the lost threshold (0.2) alone decides
    (0.3, 0, 0.25, 1, False),   # widened region: a peak of 0.25 is not enough
    (0.3, 0, 0.35, 1, True),
    (0.3, 2, 0.25, 2, True),    # still within the delay: the region is not widened, the threshold decides
    (0.3, 2, 0.25, 3, False),   # widened now
])
def test_lost_search_reacquire_score_applies_only_in_a_widened_region(reacquire, delay, peak, n_lost, ok, rng):
    found = (peak, (1, 3), (0.25, 0.125), 0.9)
    t = Tracker(ScriptedBackend([GONE] * n_lost + [found]), hanning=False, lost_threshold=0.2,
                lost_search=LostSearch(1.5, 3.0, delay, reacquire))
    f = frame(rng, h=240, w=320)
    t.init(f, (60, 40, 20, 20))
    for _ in range(n_lost):
        t.track(f)
    r = t.track(f)
    assert r.ok is ok
    assert (r.box == (60, 40, 20, 20)) is (not ok)  # a refused peak leaves the box where it was


@pytest.mark.parametrize("n_lost, centre", [
    (1, (70.0, 50.0)),        # before `scan` lost frames: the region of the held box
    (2, (40.0, 40.0)),        # then the grid over the 320 x 240 frame (80 px regions: 5 x 4 places), row by row
    (3, (100.0, 40.0)),
    (7, (40.0, 40 + 160 / 3)),  # second row
    (22, (40.0, 40.0)),       # 20 places visited: round again
])
def test_lost_search_scan_visits_a_grid_over_the_frame(n_lost, centre, rng):
    found = (0.9, (1, 3), (0.25, 0.125), 0.9)
    t = Tracker(ScriptedBackend([GONE] * n_lost + [found]), hanning=False, lost_threshold=0.2,
                lost_search=LostSearch(1.0, 1.0, 0, 0.3, 2))
    f = frame(rng, h=240, w=320)
    t.init(f, (60, 40, 20, 20))
    for _ in range(n_lost):
        assert not t.track(f).ok
    r = t.track(f)
    side = 80.0
    cx = centre[0] - side / 2 + (3 + 0.5) / 4 * side
    cy = centre[1] - side / 2 + (1 + 0.5) / 4 * side
    w, h = 0.25 * side, 0.125 * side
    assert r.ok
    np.testing.assert_allclose(r.box, (cx - w / 2, cy - h / 2, w, h), atol=1e-9)


def test_lost_search_scan_needs_the_reacquire_score(rng):
    weak = (0.25, (1, 3), (0.25, 0.125), 0.9)  # above the lost threshold, below reacquire
    t = Tracker(ScriptedBackend([GONE, GONE, weak]), hanning=False, lost_threshold=0.2,
                lost_search=LostSearch(1.0, 1.0, 0, 0.3, 2))
    f = frame(rng, h=240, w=320)
    t.init(f, (60, 40, 20, 20))
    t.track(f), t.track(f)
    r = t.track(f)
    assert not r.ok and r.box == (60, 40, 20, 20)


@pytest.mark.parametrize("coast, n_lost, frames_worth", [
    (0, 2, 0),   # off: the region stays on the last box
    (5, 1, 2),   # the frames since the box was found: the lost one and this one
    (5, 3, 4),
    (2, 3, 2),   # at most `coast` frames' worth
])
def test_lost_search_coast_moves_the_region_along_the_last_velocity(coast, n_lost, frames_worth, rng):
    moved = (0.9, (1, 2), (0.25, 0.25), 0.9)   # centre (70, 50) -> (80, 40): velocity (5, -5) after one frame
    found = (0.9, (1, 3), (0.25, 0.125), 0.9)
    t = Tracker(ScriptedBackend([moved] + [GONE] * n_lost + [found]), hanning=False, lost_threshold=0.2,
                template_updates=False, lost_search=LostSearch(coast=coast))
    f = frame(rng, h=240, w=320)
    t.init(f, (60, 40, 20, 20))
    assert t.track(f).box == pytest.approx((70, 30, 20, 20))
    lost = [t.track(f) for _ in range(n_lost)]
    assert not any(r.ok for r in lost) and all(r.box == pytest.approx((70, 30, 20, 20)) for r in lost)  # held
    r = t.track(f)
    side = 80.0
    cx, cy = 80 + 5 * frames_worth, 40 - 5 * frames_worth  # the region's centre
    w, h = 0.25 * side, 0.125 * side
    bx = cx - side / 2 + (3 + 0.5) / 4 * side
    by = cy - side / 2 + (1 + 0.5) / 4 * side
    assert r.ok
    np.testing.assert_allclose(r.box, (bx - w / 2, by - h / 2, w, h), atol=1e-9)


RIGHT = (0.9, (2, 3), (0.25, 0.25), 0.9)  # each frame the peak lies (30, 10) px from the region's centre (side 80)
CAPPED_VX = 20 * 3 / np.sqrt(10)  # a velocity along (3, 1) capped at one side (20 px) a frame: its x part


@pytest.mark.parametrize("lead, centres", [
    (0.0, [100, 130, 160]),                          # the region on the last box: +30 px a frame
    (1.0, [100, 145, 145 + CAPPED_VX + 30]),         # velocity (15, 5) after frame 1 (momentum 0.5), then capped
    (0.5, [100, 137.5, 137.5 + CAPPED_VX / 2 + 30]),  # half of it
])
def test_motion_lead_centres_the_region_ahead_of_the_box(lead, centres, rng):
    t = Tracker(ScriptedBackend([RIGHT]), hanning=False, template_updates=False, motion_lead=lead)
    f = frame(rng, h=120, w=400)
    t.init(f, (60, 40, 20, 20))
    got = [t.track(f).box for _ in centres]
    np.testing.assert_allclose([b[0] + b[2] / 2 for b in got], centres, atol=1e-9)


def test_motion_lead_does_not_lead_a_lost_target(rng):
    """While lost the region stays on the held box (coasting is LostSearch's): found again 30 px on from it."""
    t = Tracker(ScriptedBackend([RIGHT, RIGHT, GONE, RIGHT]), hanning=False, template_updates=False,
                lost_threshold=0.2, motion_lead=1.0)
    f = frame(rng, h=120, w=400)
    t.init(f, (60, 40, 20, 20))
    boxes = [t.track(f) for _ in range(4)]
    assert [r.ok for r in boxes] == [True, True, False, True]
    assert boxes[2].box == boxes[1].box  # held
    assert boxes[3].box[0] + boxes[3].box[2] / 2 == pytest.approx(145 + 30)


@pytest.mark.parametrize("stored, given, centre", [(0.0, None, 130), (1.0, None, 145), (1.0, 0.0, 130)])
def test_motion_lead_from_the_metadata(stored, given, centre, rng):
    backend = ScriptedBackend([RIGHT])
    backend.metadata = dataclasses.replace(backend.metadata, motion_lead=stored)
    t = Tracker(backend, hanning=False, template_updates=False, motion_lead=given)
    f = frame(rng, h=120, w=400)
    t.init(f, (60, 40, 20, 20))
    t.track(f)
    b = t.track(f).box
    assert b[0] + b[2] / 2 == pytest.approx(centre)


def test_lost_search_coast_velocity_counts_the_lost_frames(rng):
    """Found again 30 px on after 2 lost frames: 10 px per frame, not 30, goes into the velocity."""
    at = (0.9, CENTER, (0.25, 0.25), 0.9)   # the box centre stays (peak cell (2, 2) = the region's centre + 10 px)
    t = Tracker(ScriptedBackend([GONE, GONE, at, GONE]), hanning=False, lost_threshold=0.2,
                template_updates=False, lost_search=LostSearch(coast=1))
    f = frame(rng, h=240, w=320)
    t.init(f, (60, 40, 20, 20))
    t.track(f), t.track(f)
    r = t.track(f)  # the region (coasting at velocity 0) is the last box's: centre (70, 50) -> (80, 60)
    assert r.ok and r.box == pytest.approx((70, 50, 20, 20))
    assert t._state.velocity == pytest.approx((10 / 3 / 2, 10 / 3 / 2))  # (10, 10) over 3 frames, half of it


def test_lost_search_defaults_to_the_metadata(rng):
    backend = ScriptedBackend([GONE])
    assert Tracker(backend).lost_search == LostSearch(1.0, 1.0, 0)
    backend.metadata = dataclasses.replace(backend.metadata, lost_search=LostSearch(1.25, 2.0, 3))
    assert Tracker(backend).lost_search == LostSearch(1.25, 2.0, 3)
    assert Tracker(backend, lost_search=LostSearch()).lost_search == LostSearch()


@pytest.mark.parametrize("kwargs, message", [
    ({"growth": 0.5}, "growth"), ({"max_scale": float("inf")}, "max_scale"), ({"growth": True}, "growth"),
    ({"delay": -1}, "delay"), ({"delay": 1.5}, "delay"),
    ({"reacquire": -0.1}, "reacquire"), ({"reacquire": 1.0}, "reacquire"), ({"reacquire": True}, "reacquire"),
    ({"scan": -1}, "scan"), ({"scan": 2.5}, "scan"), ({"coast": -1}, "coast"), ({"coast": 1.5}, "coast"),
    ({"coast": True}, "coast"),
])
def test_invalid_lost_search(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        LostSearch(**kwargs)


@pytest.mark.parametrize("text, sep, expected", [
    ("1.5,3,3", ",", LostSearch(1.5, 3.0, 3)),
    ("1:1:0", ":", LostSearch()),
    ("1.5,3,10,0.3", ",", LostSearch(1.5, 3.0, 10, 0.3)),
    ("1.5,3,10,0.3,20", ",", LostSearch(1.5, 3.0, 10, 0.3, 20)),
    ("1.5,3,10,0.3,2.5", ",", "GROWTH,MAX_SCALE,DELAY"),
    ("1.5,3,10,0.3,20,1", ",", LostSearch(1.5, 3.0, 10, 0.3, 20, 1)),
    ("1.5,3,10,0.3,0,5", ",", LostSearch(1.5, 3.0, 10, 0.3, 0, 5)),
    ("1.5,3,10,0.3,0,5,1", ",", "GROWTH,MAX_SCALE,DELAY"),
    ("1.5,3,10,0.3,0,2.5", ",", "GROWTH,MAX_SCALE,DELAY"),  # coast is a frame count
    ("1.5,3", ",", "GROWTH,MAX_SCALE,DELAY"),
    ("1.5:3:3", ",", "GROWTH,MAX_SCALE,DELAY"),  # the wrong separator
    ("1.5,3,2.5", ",", "GROWTH,MAX_SCALE,DELAY"),  # delay is a frame count
    ("0.5,3,0", ",", "growth must be"),
])
def test_lost_search_parse(text, sep, expected):
    if isinstance(expected, str):
        with pytest.raises(ConfigError, match=expected):
            LostSearch.parse(text, sep)
    else:
        assert LostSearch.parse(text, sep) == expected


@pytest.mark.parametrize("ls, text", [
    (LostSearch(), "1:1:0"), (LostSearch(1.5, 3.0, 10), "1.5:3:10"), (LostSearch(1.5, 3.0, 10, 0.3), "1.5:3:10:0.3"),
    (LostSearch(1.5, 3.0, 10, 0.0, 20), "1.5:3:10:0:20"), (LostSearch(1.5, 3.0, 10, 0.3, 20), "1.5:3:10:0.3:20"),
    (LostSearch(1.5, 3.0, 10, 0.0, 0, 5), "1.5:3:10:0:0:5"), (LostSearch(coast=3), "1:1:0:0:0:3"),
])
def test_lost_search_spec_reads_back(ls, text):
    assert ls.spec(":") == text
    assert LostSearch.parse(ls.spec(","), ",") == ls


def test_ntc_update_rule_band_and_interval(rng):
    f = frame(rng)
    # s_c seen on frames 1..9; the NTC runs every 2nd frame (2, 4, 6, 8) whatever it answered, so the
    # in-band 0.6 of the unchecked frames 3, 5, 7 never counts
    confs = [0.6, 0.2, 0.6, 0.9, 0.6, 0.6, 0.6, 0.9, 0.6]
    script = [(0.9, CENTER, (0.2, 0.2), c) for c in confs]
    backend = ScriptedBackend(script)
    t = Tracker(backend, min_update_interval=2, update_band=(0.5, 0.8))
    t.init(f, (60, 40, 20, 20))
    results = [t.track(f) for _ in confs]
    checked = [r.frame_index for r in results if not np.isnan(r.confidence)]
    assert checked == [2, 4, 6, 8]
    # frame 2: 0.2 below the band; frame 4: 0.9 above it; frame 6: 0.6 -> update; frame 8: 0.9
    assert [r.frame_index for r in results if r.template_updated] == [6]
    assert [results[i - 1].confidence for i in checked] == pytest.approx([0.2, 0.9, 0.6, 0.9])
    assert backend.ntc_calls == 1 + len(checked)  # + the init run, which only encodes the templates


def test_default_band_updates_on_high_confidence_and_template_changes(rng):
    f = frame(rng)
    backend = ScriptedBackend([(0.9, (1, 1), (0.2, 0.2), 0.95)] * 12)
    t = Tracker(backend, min_update_interval=10)
    t.init(f, (60, 40, 20, 20))
    before = t._state.template_static.copy()
    tokens_before = t._state.template_tokens.copy()
    np.testing.assert_array_equal(tokens_before, backend.encode(before, before))  # dynamic = static at init
    results = [t.track(f) for _ in range(12)]
    assert [r.frame_index for r in results if r.template_updated] == [10]
    candidate = backend.candidates[-1]  # the crop at frame 10's box
    assert not np.array_equal(before, candidate)
    np.testing.assert_array_equal(t._state.template_static, before)  # the static one never changes
    # graph 1 now runs on the tokens of (static, new dynamic), as graph 2 encoded them
    np.testing.assert_array_equal(t._state.template_tokens, backend.encode(before, candidate))
    assert not np.array_equal(tokens_before, t._state.template_tokens)
    np.testing.assert_array_equal(backend.last_tokens, t._state.template_tokens)  # frames 11, 12 used them


def test_template_updates_off_never_runs_the_ntc(rng):
    f = frame(rng)
    backend = ScriptedBackend([(0.9, (1, 1), (0.2, 0.2), 0.95)] * 25)
    t = Tracker(backend, min_update_interval=1, template_updates=False)
    t.init(f, (60, 40, 20, 20))
    before = t._state.template_static.copy()
    results = [t.track(f) for _ in range(25)]
    assert not any(r.template_updated for r in results)
    assert backend.ntc_calls == 1  # the init run (template encoding) only
    assert all(np.isnan(r.confidence) for r in results)
    np.testing.assert_array_equal(backend.last_tokens, backend.encode(before, before))  # never replaced


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"template_updates": 1}, "template_updates"),
        ({"update_band": (0.8, 0.3)}, "update_band"),
        ({"update_band": (0.3,)}, "update_band"),
        ({"min_update_interval": 0}, "min_update_interval"),
        ({"lost_threshold": 1.5}, "lost_threshold"),
        ({"lost_search": (1.5, 2.0)}, "lost_search"),
        ({"lost_search": "wide"}, "lost_search"),
        ({"hanning": "yes"}, "hanning"),
        ({"window_power": -1}, "window_power"),
        ({"window_power": float("nan")}, "window_power"),
        ({"window_power": "flat"}, "window_power"),
        ({"motion_lead": -0.5}, "motion_lead"),
        ({"motion_lead": 2.5}, "motion_lead"),
        ({"motion_lead": float("inf")}, "motion_lead"),
        ({"motion_lead": True}, "motion_lead"),
        ({"scale_penalty": -0.1}, "scale_penalty"),
        ({"scale_penalty": 1.5}, "scale_penalty"),
        ({"size_lr": 1.2}, "size_lr"),
        ({"size_lr": "slow"}, "size_lr"),
        ({"clip_margin": -1}, "clip_margin"),
    ],
)
def test_invalid_options(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        Tracker(ScriptedBackend([(0.9, CENTER, (0.2, 0.2), 0.9)]), **kwargs)


@pytest.mark.parametrize("box", [(0, 0, 3, 3), (157, 117, 3, 3), (-5, 50, 10, 10), (100, 110, 40, 30), (80, 60, 1.5, 2.5)])
@pytest.mark.parametrize("lost_threshold", [0.0, None])
def test_tiny_and_border_targets_track(box, lost_threshold, micro_export, rng):
    _, g1 = micro_export
    t = Tracker(str(g1), providers=["CPUExecutionProvider"], lost_threshold=lost_threshold)
    f = frame(rng)
    t.init(f, box)
    for _ in range(5):
        r = t.track(f)
        x, y, w, h = r.box
        assert w > 0 and h > 0 and 0 <= x <= 160 and 0 <= y <= 120
        assert x + w <= 160 + 1e-9 and y + h <= 120 + 1e-9


def test_one_model_serves_many_trackers_in_threads(micro_export, rng):
    """Instances are not thread-safe, but instances sharing one OnnxModel may run in parallel
    threads and give exactly the answers they give alone."""
    _, g1 = micro_export
    model = OnnxModel(g1, providers=["CPUExecutionProvider"], intra_op_threads=1)
    frames = [frame(rng) for _ in range(15)]
    boxes = [(20, 20, 30, 20), (90, 60, 16, 24), (50, 80, 10, 10), (120, 10, 25, 25)]

    def run(box):
        t = Tracker(model)
        t.init(frames[0], box)
        return [t.track(f).box for f in frames[1:]]

    alone = [run(b) for b in boxes]
    threaded = [None] * len(boxes)

    def worker(i):
        threaded[i] = run(boxes[i])

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(boxes))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert threaded == alone


def test_reset_requires_init_again(rng):
    t = Tracker(ScriptedBackend([(0.9, CENTER, (0.2, 0.2), 0.9)]))
    t.init(frame(rng), (60, 40, 20, 20))
    t.reset()
    with pytest.raises(NotInitializedError):
        t.track(frame(rng))
