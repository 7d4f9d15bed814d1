import numpy as np
import pytest

from matrack_rt.geometry import (
    clip_box, coasted_box, crop, crop_info, cxcywh_to_xywh, decode_peak, hanning_window, led_box, lost_search_scale,
    scan_centres, update_velocity,
)


def test_crop_region_follows_sample_target():
    info = crop_info((10, 20, 30, 40), 2.0, 64)
    side = np.ceil(np.sqrt(30 * 40) * 2.0)
    assert info.scale == pytest.approx(64 / side)
    assert info.x0 == pytest.approx(25 - side / 2)
    assert info.y0 == pytest.approx(40 - side / 2)


@pytest.mark.parametrize("box, factor, min_side, side", [
    ((10, 20, 5, 5), 4.0, 0, 20),       # OSTrack's rule
    ((10, 20, 5, 5), 4.0, 64, 64),      # a tiny target: the floor wins
    ((10, 20, 30, 40), 4.0, 64, 139),   # ceil(sqrt(1200) * 4) = 139 > 64: the floor does nothing
    ((10, 20, 16, 16), 4.0, 64, 64),    # exactly at the floor
])
def test_crop_side_has_a_floor_and_stays_centred(box, factor, min_side, side):
    info = crop_info(box, factor, 128, min_side)
    assert info.scale == pytest.approx(128 / side)
    x, y, w, h = box
    assert (info.x0 + side / 2, info.y0 + side / 2) == pytest.approx((x + w / 2, y + h / 2))


@pytest.mark.parametrize("box", [(40.0, 30.0, 20.0, 10.0), (0.5, 0.5, 3.0, 2.0), (85.0, 60.0, 14.0, 19.0)])
def test_crop_maps_a_bright_square_to_where_to_crop_says(box, rng):
    frame = (rng.random((100, 120, 3)) * 40).astype(np.uint8)
    x, y, w, h = (int(v) for v in (30, 40, 16, 16))
    frame[y:y + h, x:x + w] = 255
    info = crop_info(box, 4.0, 128)
    out = crop(frame, info)
    expect = info.to_crop(np.array([x, y, w, h], float))
    ys, xs = np.nonzero(out[..., 0] > 200)
    if expect[0] + expect[2] <= 0 or expect[0] >= 128 or expect[1] + expect[3] <= 0 or expect[1] >= 128:
        assert xs.size == 0
        return
    # bright pixels lie inside the predicted square, within one output pixel (bilinear edges)
    assert xs.min() >= expect[0] - 1 and xs.max() <= expect[0] + expect[2] + 1
    assert ys.min() >= expect[1] - 1 and ys.max() <= expect[1] + expect[3] + 1


def test_crop_pads_with_zeros_outside_the_frame():
    frame = np.full((50, 50, 3), 200, np.uint8)
    out = crop(frame, crop_info((0, 0, 10, 10), 4.0, 64))
    assert out[0, 0].tolist() == [0, 0, 0]
    assert out[-1, -1].tolist() == [200, 200, 200]


def test_crop_info_roundtrip(rng):
    info = crop_info(rng.uniform(1, 50, 4), 4.0, 128)
    b = rng.uniform(0, 100, 4)
    np.testing.assert_allclose(info.to_frame(info.to_crop(b)), b, atol=1e-9)


def test_hanning_window_matches_ostrack():
    w = hanning_window(16)
    k = np.arange(1, 17)
    h = 0.5 * (1 - np.cos(2 * np.pi * k / 17))
    np.testing.assert_allclose(w, np.outer(h, h), rtol=1e-6)
    assert w.shape == (16, 16) and w.min() > 0


@pytest.mark.parametrize("power, edge, centre", [
    (1.0, 0.5 * (1 - np.cos(2 * np.pi / 8)), 1.0),  # OSTrack's: the edge cell of a 7-cell map weighs 0.146
    (0.5, np.sqrt(0.5 * (1 - np.cos(2 * np.pi / 8))), 1.0),
    (0.0, 1.0, 1.0),  # no window
])
def test_hanning_window_power(power, edge, centre):
    w = hanning_window(7, power)
    assert w.dtype == np.float32 and w.shape == (7, 7)
    assert w[3, 0] == pytest.approx(edge, rel=1e-6) and w[3, 3] == pytest.approx(centre)
    np.testing.assert_allclose(w, hanning_window(7) ** power, rtol=1e-5)  # the power of OSTrack's window


@pytest.mark.parametrize("power", [-0.5, float("nan"), float("inf"), True, "1"])
def test_hanning_window_refuses_bad_powers(power):
    with pytest.raises(ValueError, match="window power"):
        hanning_window(7, power)


def test_decode_peak_on_a_hand_made_map():
    f = 8
    score = np.zeros((f, f), np.float32)
    score[5, 2] = 0.9  # row 5 (y), column 2 (x)
    score[0, 0] = 0.95  # stronger but at the corner: the window suppresses it
    size = np.zeros((2, f, f), np.float32)
    size[:, 5, 2] = (0.25, 0.5)
    off = np.zeros((2, f, f), np.float32)
    off[:, 5, 2] = (0.5, 0.25)
    box, peak, raw = decode_peak(score, size, off, hanning_window(f))
    np.testing.assert_allclose(box, [(2 + 0.5) / 8, (5 + 0.25) / 8, 0.25, 0.5])
    assert raw == pytest.approx(0.9)
    assert peak == pytest.approx(0.9 * hanning_window(f)[5, 2])
    box_nowin, _, raw2 = decode_peak(score, size, off, None)
    assert raw2 == pytest.approx(0.95) and box_nowin[0] == pytest.approx(0.0)


@pytest.mark.parametrize(
    "box, expected",
    [
        ((10, 10, 20, 20), (10, 10, 20, 20)),
        ((-5, -5, 20, 20), (0, 0, 15, 15)),
        ((95, 10, 20, 20), (95, 10, 5, 20)),
        ((150, 10, 20, 20), (98, 10, 2, 20)),  # fully right of the frame: keeps `margin` px inside
        ((10, 10, 0.5, 0.5), (10, 10, 2, 2)),  # tiny: at least margin
    ],
)
def test_clip_box(box, expected):
    np.testing.assert_allclose(clip_box(box, 100, 80, margin=2.0), expected)


def test_cxcywh_to_xywh():
    np.testing.assert_allclose(cxcywh_to_xywh([5, 5, 4, 2]), [3, 4, 4, 2])


@pytest.mark.parametrize("lost_frames, growth, max_scale, expected", [
    (0, 1.5, 3.0, 1.0),        # tracking: the ordinary region
    (1, 1.5, 3.0, 1.5),
    (2, 1.5, 3.0, 2.25),
    (3, 1.5, 3.0, 3.0),        # 3.375 capped
    (100_000, 1.5, 3.0, 3.0),  # a long loss neither overflows nor grows past the cap
    (5, 1.0, 3.0, 1.0),        # growth 1: hold still
    (5, 2.0, 1.0, 1.0),        # cap 1: hold still
])
def test_lost_search_scale(lost_frames, growth, max_scale, expected):
    assert lost_search_scale(lost_frames, growth, max_scale) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("width, height, side, overlap, expected", [
    (480, 360, 240, 0.25, [(x, y) for y in (120, 240) for x in (120, 240, 360)]),
    (100, 50, 200, 0.25, [(50, 25)]),                  # one region covers the frame
    (300, 100, 100, 0.0, [(50, 50), (150, 50), (250, 50)]),  # exact fit, no overlap
    (301, 100, 100, 0.0, [(50, 50), (117, 50), (184, 50), (251, 50)]),  # one px more: one region more
])
def test_scan_centres(width, height, side, overlap, expected):
    got = scan_centres(width, height, side, overlap)
    np.testing.assert_allclose(got, expected, atol=1e-9)


@pytest.mark.parametrize("width, height, side, overlap", [(480, 360, 80, 0.25), (640, 480, 137.5, 0.5), (50, 400, 30, 0.1)])
def test_scan_centres_cover_the_frame(width, height, side, overlap):
    c = np.array(scan_centres(width, height, side, overlap))
    for axis, n in ((0, width), (1, height)):
        v = np.unique(c[:, axis])
        assert v[0] - side / 2 <= 0 + 1e-9 and v[-1] + side / 2 >= n - 1e-9  # edges reached
        assert np.all(np.diff(v) <= side * (1 - overlap) + 1e-9)             # neighbours overlap as asked
    assert len(c) == len(np.unique(c[:, 0])) * len(np.unique(c[:, 1]))


@pytest.mark.parametrize("side, overlap", [(0, 0.25), (-5, 0.25), (80, 1.0), (80, -0.1)])
def test_scan_centres_rejects(side, overlap):
    with pytest.raises(ValueError):
        scan_centres(480, 360, side, overlap)


@pytest.mark.parametrize("velocity, old, new, frames, expected", [
    ((0, 0), (0, 0, 10, 10), (4, -2, 10, 10), 1, (2, -1)),     # half the old estimate, half the step
    ((4, 0), (0, 0, 10, 10), (4, 0, 10, 10), 1, (4, 0)),       # a steady motion stays
    ((0, 0), (0, 0, 10, 10), (12, 0, 10, 10), 3, (2, 0)),      # a step over 3 frames (2 of them lost): 4 per frame
    ((0, 0), (0, 0, 10, 10), (2, 2, 14, 14), 1, (2, 2)),       # the centre moves (5, 5) -> (9, 9), not the corner
    ((0, 0), (0, 0, 10, 10), (60, 80, 10, 10), 1, (6, 8)),     # a 100 px jump: capped at one side (10) per frame
])
def test_update_velocity(velocity, old, new, frames, expected):
    np.testing.assert_allclose(update_velocity(np.array(velocity, float), old, new, frames), expected, atol=1e-12)


@pytest.mark.parametrize("lost_frames, coast, expected", [
    (0, 5, (10, 20, 8, 6)),    # tracking: the box itself
    (1, 0, (10, 20, 8, 6)),    # coasting off
    (1, 5, (16, 16, 8, 6)),    # 2 frames since it was found: 2 x (3, -2)
    (3, 5, (22, 12, 8, 6)),
    (9, 5, (25, 10, 8, 6)),    # at most 5 frames' worth
])
def test_coasted_box(lost_frames, coast, expected):
    np.testing.assert_allclose(coasted_box((10, 20, 8, 6), np.array([3.0, -2.0]), lost_frames, coast), expected)


@pytest.mark.parametrize("lead, expected", [
    (0.0, (10, 20, 8, 6)),     # off: the box itself
    (0.5, (11.5, 19, 8, 6)),   # half a frame's worth of (3, -2)
    (2.0, (16, 16, 8, 6)),     # the size never moves
])
def test_led_box(lead, expected):
    np.testing.assert_allclose(led_box((10, 20, 8, 6), np.array([3.0, -2.0]), lead), expected)


@pytest.mark.parametrize("pred, last, k, expected", [
    ((0.2, 0.2), (0.2, 0.2), 0.5, 1.0),                                  # the same size: no penalty
    ((0.4, 0.4), (0.2, 0.2), 0.0, 1.0),                                  # k 0: none
    ((0.4, 0.4), (0.2, 0.2), 0.5, float(np.exp(-(2.0 - 1) * 0.5))),      # twice the size (padding scales too)
    ((0.1, 0.1), (0.2, 0.2), 0.5, float(np.exp(-(2.0 - 1) * 0.5))),      # half: the same penalty as twice
    ((0.4, 0.1), (0.2, 0.2), 0.5,                                        # aspect 4:1 and the padded size 1.19x
     float(np.exp(-(4.0 * np.sqrt(0.65 * 0.35) / 0.4 - 1) * 0.5))),
])
def test_size_change_penalty_is_siamrpns(pred, last, k, expected):
    from matrack_rt.geometry import size_change_penalty

    size = np.array(pred, np.float32).reshape(2, 1, 1)
    assert size_change_penalty(size, np.array(last), k)[0, 0] == pytest.approx(expected, rel=1e-5)


def test_rank_weight_moves_the_peak_but_not_the_score_it_reports():
    from matrack_rt.geometry import decode_peak

    score = np.array([[0.9, 0.8], [0.1, 0.1]], np.float32)
    size = np.full((2, 2, 2), 0.25, np.float32)
    offset = np.full((2, 2, 2), 0.5, np.float32)
    weight = np.array([[0.5, 1.0], [1.0, 1.0]], np.float32)   # the first cell's size jumps
    box, value, raw = decode_peak(score, size, offset, None, weight)
    assert box[:2].tolist() == [0.75, 0.25] and value == pytest.approx(0.8) and raw == pytest.approx(0.8)
    box, value, _ = decode_peak(score, size, offset)
    assert box[:2].tolist() == [0.25, 0.25] and value == pytest.approx(0.9)
