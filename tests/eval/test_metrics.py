import numpy as np
import pytest

from matrack_rt.errors import InvalidBoxError
from matrack_rt.eval.metrics import (
    NORM_PRECISION_THRESHOLDS, PRECISION_THRESHOLDS, SUCCESS_THRESHOLDS, center_distances,
    dataset_scores, hidden_spans, ope_scores, overlap_ratio, paired_auc_difference, reacquisition, scores_by_size,
    scores_by_visibility, size_bin_label, success_curve,
    on_target, target_size_px,
)


def test_perfect_tracking_scores_one():
    gt = np.array([[10, 10, 20, 20], [12, 11, 20, 22]], float)
    s = ope_scores(gt, gt)
    # IoU 1 > every threshold but 1.0 itself (strict >): 20 of 21 points
    assert s["auc"] == pytest.approx(20 / 21)
    assert s["precision"] == 1.0 and s["norm_precision"] == 1.0


def test_hand_computed_iou_and_curves():
    gt = np.array([[1, 1, 10, 10], [1, 1, 10, 10]], float)
    pred = np.array([[6, 1, 10, 10], [1, 1, 10, 10]], float)  # IoU 50/150 = 1/3, and 1
    np.testing.assert_allclose(overlap_ratio(pred, gt), [1 / 3, 1.0])
    curve = success_curve(pred, gt)
    # thresholds 0, .05, ..., .30 -> both frames (1.0); .35 ... .95 -> one (0.5); 1.0 -> none
    expect = np.where(SUCCESS_THRESHOLDS < 1 / 3, 1.0, np.where(SUCCESS_THRESHOLDS < 1.0, 0.5, 0.0))
    np.testing.assert_allclose(curve, expect)
    s = ope_scores(pred, gt)
    assert s["auc"] == pytest.approx(expect.mean())
    # centre distance 5 px for frame 0 -> hit at 20 px
    assert s["precision"] == 1.0
    # normalized: 5/10 = 0.5 > 0.2 -> frame 0 misses, frame 1 hits
    assert s["norm_precision"] == 0.5


def test_centres_use_w_minus_one_over_two():
    gt = np.array([[0, 0, 11, 11]], float)  # centre (5, 5)
    pred = np.array([[3, 4, 1, 1]], float)  # centre (3, 4): distance sqrt(5)
    assert center_distances(pred, gt)[0] == pytest.approx(np.sqrt(5))


@pytest.mark.parametrize(
    "bad_gt",
    [[np.nan, 5, 10, 10], [0, 5, 10, 10], [5, 0, 10, 10], [5, 5, 0, 10], [5, 5, 10, -1]],
)
def test_invalid_ground_truth_is_a_miss_for_success(bad_gt):
    gt = np.array([bad_gt], float)
    pred = np.array([[5, 5, 10, 10]], float)
    assert overlap_ratio(pred, gt)[0] == -1
    assert success_curve(pred, gt).max() == 0.0


@pytest.mark.parametrize(
    "bad_gt, hit",
    [
        ([np.nan, 5, 10, 10], True),  # centre NaN -> distance -1 -> hit
        ([-20, 5, 10, 10], True),  # centre x = -15.5 <= 0 -> hit
        ([0, 5, 10, 10], False),  # centre x = 4.5 > 0: valid, and the prediction is far
    ],
)
def test_invalid_ground_truth_centre_is_a_hit_for_precision(bad_gt, hit):
    gt = np.array([bad_gt], float)
    pred = np.array([[300, 300, 10, 10]], float)
    s = ope_scores(pred, gt)
    assert s["precision"] == (1.0 if hit else 0.0)


def test_all_frames_in_the_denominator():
    gt = np.array([[1, 1, 10, 10]] * 4, float)
    pred = np.array([[1, 1, 10, 10], [np.nan] * 4, [500, 500, 10, 10], [1, 1, 10, 10]], float)
    assert success_curve(pred, gt)[0] == 0.5  # NaN prediction counts as a miss, not dropped


@pytest.mark.parametrize("pred, gt", [(np.zeros((3, 4)), np.zeros((2, 4))), (np.zeros((3, 3)), np.zeros((3, 3)))])
def test_shape_errors(pred, gt):
    with pytest.raises(InvalidBoxError):
        ope_scores(pred, gt)


def _reference_ope(pred, gt):
    """An independent, loop-based implementation of the same rules (written from DESIGN.md sec. 4)."""
    n = len(gt)
    ious, d, dn = [], [], []
    for p, g in zip(pred, gt):
        if all(v > 0 for v in g):  # NaN fails
            x1, y1 = max(p[0], g[0]), max(p[1], g[1])
            x2, y2 = min(p[0] + p[2], g[0] + g[2]), min(p[1] + p[3], g[1] + g[3])
            inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
            union = p[2] * p[3] + g[2] * g[3] - inter
            ious.append(min(1.0, max(0.0, inter / union)) if union > 0 else 0.0)
        else:
            ious.append(-1.0)
        pc = (p[0] + (p[2] - 1) / 2, p[1] + (p[3] - 1) / 2)
        gc = (g[0] + (g[2] - 1) / 2, g[1] + (g[3] - 1) / 2)
        ok = gc[0] > 0 and gc[1] > 0
        d.append(((pc[0] - gc[0]) ** 2 + (pc[1] - gc[1]) ** 2) ** 0.5 if ok else -1.0)
        pn = (pc[0] / (g[2] + 1e-16), pc[1] / (g[3] + 1e-16))
        gn = (gc[0] / (g[2] + 1e-16), gc[1] / (g[3] + 1e-16))
        okn = gn[0] > 0 and gn[1] > 0
        dn.append(((pn[0] - gn[0]) ** 2 + (pn[1] - gn[1]) ** 2) ** 0.5 if okn else -1.0)
    auc = np.mean([sum(i > t for i in ious) / n for t in SUCCESS_THRESHOLDS])
    prec = sum(x <= PRECISION_THRESHOLDS[20] for x in d) / n
    nprec = sum(x <= NORM_PRECISION_THRESHOLDS[20] for x in dn) / n
    return auc, prec, nprec


@pytest.mark.parametrize("seed", range(5))
def test_agrees_with_an_independent_implementation(seed):
    rng = np.random.default_rng(seed)
    n = 200
    gt = np.column_stack([rng.uniform(-20, 300, n), rng.uniform(-20, 300, n), rng.uniform(-5, 80, n), rng.uniform(-5, 80, n)])
    gt[rng.random(n) < 0.05] = np.nan
    pred = gt + rng.normal(0, 15, gt.shape)
    pred[:, 2:] = np.abs(pred[:, 2:])
    s = ope_scores(pred, gt)
    auc, prec, nprec = _reference_ope(pred, gt)
    assert s["auc"] == pytest.approx(auc, abs=1e-12)
    assert s["precision"] == pytest.approx(prec, abs=1e-12)
    assert s["norm_precision"] == pytest.approx(nprec, abs=1e-12)


def test_dataset_scores_average_sequences():
    a = ope_scores(np.array([[0, 0, 10, 10.]]), np.array([[0, 0, 10, 10.]]))
    b = ope_scores(np.array([[50, 50, 10, 10.]]), np.array([[0, 0, 10, 10.]]))
    d = dataset_scores([a, b])
    assert d["auc"] == pytest.approx((a["auc"] + b["auc"]) / 2)
    # standard error of the mean over sequences: |a - b| / 2 for two
    assert d["auc_sem"] == pytest.approx(abs(a["auc"] - b["auc"]) / 2)
    assert dataset_scores([a])["auc_sem"] == 0.0
    np.testing.assert_allclose(d["success_curve"], (a["success_curve"] + b["success_curve"]) / 2)


@pytest.mark.parametrize("gt, expected", [
    ([[0, 0, 4, 9]], 6.0),                                   # sqrt(4 * 9)
    ([[0, 0, 4, 4], [0, 0, 0, 0], [5, 5, 16, 16]], 10.0),    # invisible frames do not count; median of 4, 16
    ([[0, 0, 2, 2], [0, 0, 3, 3], [0, 0, 30, 30]], 3.0),     # a median, not a mean
])
def test_target_size_px(gt, expected):
    assert target_size_px(np.array(gt, float)) == pytest.approx(expected)


def test_target_size_of_a_sequence_never_visible_is_an_error():
    with pytest.raises(InvalidBoxError, match="no visible"):
        target_size_px(np.zeros((3, 4)))


@pytest.mark.parametrize("size, label", [(0.5, "<8"), (7.99, "<8"), (8.0, "8-16"), (15.9, "8-16"), (16, "16-32"),
                                         (32.0, ">=32"), (400, ">=32")])
def test_size_bin_label(size, label):
    assert size_bin_label(size) == label


def test_scores_by_size_averages_within_bins_and_skips_empty_ones():
    per = [{"auc": 0.2, "precision": 0.4, "target_size_px": 5}, {"auc": 0.4, "precision": 0.6, "target_size_px": 7},
           {"auc": 0.9, "precision": 1.0, "target_size_px": 50}]
    out = scores_by_size(per)
    assert list(out) == ["<8", ">=32"]
    assert out["<8"] == {"sequences": 2, "auc": pytest.approx(0.3), "precision": pytest.approx(0.5)}
    assert out[">=32"]["sequences"] == 1 and out[">=32"]["auc"] == pytest.approx(0.9)


@pytest.mark.parametrize("a, b, mean, sem, wins, losses, ties", [
    ({"x": 0.5, "y": 0.7}, {"x": 0.4, "y": 0.4}, 0.2, 0.1, 2, 0, 0),      # diffs 0.1, 0.3
    ({"x": 0.5, "y": 0.2, "z": 0.3}, {"x": 0.5, "y": 0.4, "z": 0.1}, 0.0, 0.2 / 3 ** 0.5, 1, 1, 1),  # diffs 0, -0.2, 0.2
    ({"x": 0.6}, {"x": 0.5}, 0.1, 0.0, 1, 0, 0),                           # one sequence: no spread
])
def test_paired_auc_difference(a, b, mean, sem, wins, losses, ties):
    out = paired_auc_difference(a, b)
    assert out["mean"] == pytest.approx(mean) and out["sem"] == pytest.approx(sem)
    assert (out["wins"], out["losses"], out["ties"], out["sequences"]) == (wins, losses, ties, len(a))


@pytest.mark.parametrize("a, b, message", [
    ({"x": 0.5}, {"y": 0.5}, "different sequences"),
    ({}, {}, "no sequences"),
])
def test_paired_auc_difference_errors(a, b, message):
    with pytest.raises(InvalidBoxError, match=message):
        paired_auc_difference(a, b)


@pytest.mark.parametrize("valid, min_frames, spans", [
    ([1, 1, 1, 1, 1], 3, []),
    ([1, 1, 0, 0, 0, 1, 1], 3, [(2, 5)]),
    ([1, 1, 0, 0, 1, 1], 3, []),                      # two frames: shorter than min_frames
    ([1, 1, 0, 0, 1, 1], 2, [(2, 4)]),
    ([1, 0, 0, 0, 1, 0, 0, 0], 3, [(1, 4), (5, 8)]),  # one at the end of the sequence too
    ([0, 0, 0, 1, 1], 2, [(1, 3)]),                   # frame 0 is the init frame, never hidden
])
def test_hidden_spans(valid, min_frames, spans):
    assert hidden_spans(np.array(valid, bool), min_frames) == spans


def _boxes(n, at=(10.0, 10.0, 20.0, 20.0)):
    return np.tile(np.array(at, float), (n, 1))


@pytest.mark.parametrize("hits_from, within, reacquired, frames", [
    (6, 30, 1, [1]),     # the target returns at frame 5; the box is on it one frame later
    (5, 30, 1, [0]),     # on it at once
    (None, 30, 0, []),   # never on it again
    (9, 3, 0, []),       # on it only after the look-ahead
])
def test_reacquisition_counts_frames_from_the_return(hits_from, within, reacquired, frames):
    n = 12
    gt = _boxes(n)
    gt[2:5] = np.nan
    valid = np.isfinite(gt).all(1)
    pred = _boxes(n, (200.0, 200.0, 20.0, 20.0))
    pred[:2] = gt[:2]
    if hits_from is not None:
        pred[hits_from:] = gt[hits_from:]
    out = reacquisition(pred, gt, valid, min_hidden=3, within=within)
    assert out == {"spans": 1, "reacquired": reacquired, "frames": frames}


def test_reacquisition_looks_only_up_to_the_next_span_and_checks_lengths():
    gt = _boxes(14)
    gt[2:5] = np.nan
    gt[7:10] = np.nan
    valid = np.isfinite(gt).all(1)
    pred = _boxes(14, (200.0, 200.0, 20.0, 20.0))
    pred[11:] = gt[11:]  # on target only after the second span: the first is not re-acquired
    assert reacquisition(pred, gt, valid) == {"spans": 2, "reacquired": 1, "frames": [1]}
    with pytest.raises(InvalidBoxError, match="visibility flags"):
        reacquisition(pred, gt, valid[:-1])


def test_scores_by_visibility_splits_sequences_and_pools_spans():
    per = [{"auc": 0.8, "hidden_spans": 0, "reacquired": 0, "reacquire_frames": []},
           {"auc": 0.4, "hidden_spans": 2, "reacquired": 1, "reacquire_frames": [4]},
           {"auc": 0.2, "hidden_spans": 1, "reacquired": 1, "reacquire_frames": [10]}]
    out = scores_by_visibility(per)
    assert out["always_visible"] == {"sequences": 1, "auc": 0.8}
    assert out["hidden"] == pytest.approx({"sequences": 2, "auc": 0.3, "spans": 3, "reacquired_fraction": 2 / 3,
                                           "median_frames_to_reacquire": 7.0})
    assert set(scores_by_visibility(per[:1])) == {"always_visible"}


@pytest.mark.parametrize("box, truth, expected", [
    ((10, 10, 20, 20), (10, 10, 20, 20), True),    # the same box
    ((29, 10, 20, 20), (10, 10, 20, 20), True),    # centre 19 px off, side 20
    ((31, 10, 20, 20), (10, 10, 20, 20), False),   # 21 px off
    ((10, 10, 80, 80), (40, 40, 20, 20), True),    # loose box, same centre
    ((13, 10, 2, 2), (10, 10, 2, 2), True),        # a 2 px target: the 5 px floor
    ((16, 10, 2, 2), (10, 10, 2, 2), False),
    ((10, 10, 4, 4), (0, 0, 0, 0), False),         # no truth box (pysot's zero box)
])
def test_on_target_reads_the_centre_against_the_targets_side(box, truth, expected):
    assert on_target(box, np.array(truth, float)) is expected


def _iou_track(ious):
    """Predicted boxes whose IoU with a fixed 10x10 truth box is 1 (on) or 0 (off), frame by frame."""
    gt = np.tile([5.0, 5.0, 10.0, 10.0], (len(ious), 1))
    pred = np.array([[5.0, 5.0, 10.0, 10.0] if on else [50.0, 50.0, 10.0, 10.0] for on in ious])
    return pred, gt


@pytest.mark.parametrize("track, valid_off, within, events", [
    ([1] * 10, (), 3, []),                              # never off
    ([1, 1, 0, 0, 0, 0, 0, 0], (), 3, [2]),             # off for good: one event where it fell
    ([1, 1, 0, 1, 1, 1], (), 3, []),                    # back within the window: no failure
    ([1, 1, 0, 0, 0, 1, 1], (), 2, [2]),                # back, but only after the window
    ([1, 0, 0, 0, 1, 1, 0, 0, 0, 0], (), 2, [1, 6]),    # two failures, a recovery between
    ([1, 1, 0, 0, 0, 0], (2, 3, 4, 5), 2, []),          # the target is hidden: not the tracker's failure
    ([1, 1, 1, 0, 1, 0, 0], (4,), 2, [3]),              # a hidden frame is skipped, not a recovery
])
def test_failure_events_count_falls_to_zero_that_do_not_recover(track, valid_off, within, events):
    from matrack_rt.eval.metrics import failure_events

    pred, gt = _iou_track(track)
    valid = np.ones(len(track), bool)
    valid[list(valid_off)] = False
    assert failure_events(pred, gt, valid, within) == events


def test_relative_size_bins_use_the_share_of_the_frame():
    from matrack_rt.eval.metrics import RELATIVE_SIZE_BIN_EDGES, scores_by_size

    seqs = [{"auc": a, "precision": a, "target_size_percent": pct, "target_size_px": 20.0}
            for a, pct in ((0.2, 1.0), (0.4, 3.0), (0.6, 4.9), (0.8, 12.0))]
    bins = scores_by_size(seqs, RELATIVE_SIZE_BIN_EDGES, "target_size_percent")
    assert list(bins) == ["<2", "2-5", ">=10"]  # one absolute bin for all four, three relative ones
    assert bins["2-5"] == {"sequences": 2, "auc": pytest.approx(0.5), "precision": pytest.approx(0.5)}
    assert list(scores_by_size(seqs)) == ["16-32"]
