"""One-pass evaluation (OPE) metrics exactly as pysot-toolkit computes them for the nighttime
benchmarks (``pysot/utils/statistics.py``, ``pysot/evaluation/ope_benchmark.py``; DESIGN.md sec. 4).

Boxes are (N, 4) arrays of ``(x, y, w, h)``; right = x + w, bottom = y + h.
- Success: IoU per frame; frames whose ground truth does not have all of x, y, w, h > 0 (NaN
  included) get IoU -1, a miss at every threshold. Curve at ``np.arange(0, 1.05, 0.05)`` (21 points)
  with strict ``IoU > thr``; AUC = mean of the curve.
- Precision: centres x + (w - 1) / 2, y + (h - 1) / 2; curve at 0..50 px (``<=``); reported at 20 px.
- Normalized precision: centres divided by the ground-truth (w, h) (+1e-16) before the distance;
  curve at 0..0.50 step 0.01 (``<=``); reported at 0.20.
- For both precisions, frames whose ground-truth centre (normalized, for P_norm) does not have both
  coordinates > 0 (NaN included) get distance -1, a hit at every threshold. The denominator is always all frames.
Some forks differ (UDAT checks only w, h > 0; pytracking forces pred[0] = gt[0]); we follow pysot.
"""

from __future__ import annotations

import numpy as np

from ..errors import InvalidBoxError

SUCCESS_THRESHOLDS = np.arange(0, 1.05, 0.05)
PRECISION_THRESHOLDS = np.arange(0, 51, 1)
NORM_PRECISION_THRESHOLDS = np.arange(0, 51, 1) / 100.0


def _check(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.ndim != 2 or pred.shape[1] != 4 or gt.ndim != 2 or gt.shape[1] != 4:
        raise InvalidBoxError(f"pred and gt must be (N, 4) arrays, got {pred.shape} and {gt.shape}")
    if pred.shape[0] != gt.shape[0]:
        raise InvalidBoxError(f"pred has {pred.shape[0]} boxes but gt has {gt.shape[0]}; they must match")
    return pred, gt


def overlap_ratio(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU per frame, clipped to [0, 1]; -1 where the ground truth is invalid (pysot's rule)."""
    pred, gt = _check(pred, gt)
    left = np.maximum(pred[:, 0], gt[:, 0])
    right = np.minimum(pred[:, 0] + pred[:, 2], gt[:, 0] + gt[:, 2])
    top = np.maximum(pred[:, 1], gt[:, 1])
    bottom = np.minimum(pred[:, 1] + pred[:, 3], gt[:, 1] + gt[:, 3])
    inter = np.maximum(0, right - left) * np.maximum(0, bottom - top)
    union = pred[:, 2] * pred[:, 3] + gt[:, 2] * gt[:, 3] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.clip(np.nan_to_num(inter / union, nan=0.0, posinf=0.0, neginf=0.0), 0, 1)
    with np.errstate(invalid="ignore"):
        valid = np.all(gt > 0, axis=1)  # NaN compares False
    return np.where(valid, iou, -1.0)


def success_curve(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    iou = overlap_ratio(pred, gt)
    return np.array([(iou > t).mean() if iou.size else 0.0 for t in SUCCESS_THRESHOLDS])


def _centers(b: np.ndarray) -> np.ndarray:
    return np.stack([b[:, 0] + (b[:, 2] - 1) / 2, b[:, 1] + (b[:, 3] - 1) / 2], 1)


def _distance_curve(dist: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.array([(dist <= t).mean() if dist.size else 0.0 for t in thresholds])


def center_distances(pred: np.ndarray, gt: np.ndarray, normalized: bool = False) -> np.ndarray:
    pred, gt = _check(pred, gt)
    pc, gc = _centers(pred), _centers(gt)
    if normalized:
        size = gt[:, 2:] + 1e-16
        pc, gc = pc / size, gc / size
    dist = np.sqrt(((pc - gc) ** 2).sum(1))
    with np.errstate(invalid="ignore"):
        valid = np.all(gc > 0, axis=1)  # pysot tests the (normalized, if so) ground-truth centre
    return np.where(valid, dist, -1.0)


def on_target(box, truth) -> bool:
    """The box centre within the target's side (the square root of its area, at least 5 px) of the true
    centre: the tracker is on the target, however loose its box (a tiny target's IoU is too brittle)."""
    dist = center_distances(np.array([box], float), np.array([truth], float))[0]
    return bool(0 <= dist < max(np.sqrt(truth[2] * truth[3]), 5.0))


def precision_curve(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return _distance_curve(center_distances(pred, gt), PRECISION_THRESHOLDS)


def norm_precision_curve(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    return _distance_curve(center_distances(pred, gt, normalized=True), NORM_PRECISION_THRESHOLDS)


def ope_scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Per-sequence OPE numbers as fractions in [0, 1]: ``auc``, ``precision`` (20 px),
    ``norm_precision`` (0.2), plus the three curves (``success_curve``, ``precision_curve``,
    ``norm_precision_curve``)."""
    s, p, n = success_curve(pred, gt), precision_curve(pred, gt), norm_precision_curve(pred, gt)
    return {
        "auc": float(s.mean()), "precision": float(p[20]), "norm_precision": float(n[20]),
        "success_curve": s, "precision_curve": p, "norm_precision_curve": n,
    }


def mean_of_runs(runs: list[dict]) -> dict:
    """One sequence's numbers from several runs over it (``--restarts``): the mean of each value and
    curve, so the sequence still counts once in :func:`dataset_scores`."""
    if not runs:
        raise InvalidBoxError("no runs to average")
    return {k: (np.mean([r[k] for r in runs], axis=0) if isinstance(runs[0][k], np.ndarray)
                else float(np.mean([r[k] for r in runs]))) for k in runs[0]}


def dataset_scores(per_sequence: list[dict]) -> dict:
    """Dataset numbers = mean over sequences of the per-sequence values (pysot), and ``auc_sem``, the
    standard error of that mean AUC over sequences (0 for one sequence): on a handful of sequences one
    of them flipping moves the mean by several points, and the SEM says how far to trust a gap."""
    if not per_sequence:
        raise InvalidBoxError("no sequences to average")
    out = {k: float(np.mean([s[k] for s in per_sequence])) for k in ("auc", "precision", "norm_precision")}
    aucs = np.array([s["auc"] for s in per_sequence], float)
    out["auc_sem"] = float(aucs.std(ddof=1) / np.sqrt(len(aucs))) if len(aucs) > 1 else 0.0
    for k in ("success_curve", "precision_curve", "norm_precision_curve"):
        out[k] = np.mean([s[k] for s in per_sequence], axis=0)
    return out


# Target-size bins of the breakdown (px, the geometric mean of w and h): under 8 px is what UAV
# benchmarks call a tiny object, where a one-pixel error already costs a large share of the IoU.
SIZE_BIN_EDGES = (8.0, 16.0, 32.0)
# The same size relative to the frame (percent of sqrt(W * H)), which does not change when a dataset's frames are
# rescaled: UAV123 / LaSOT call a target small by its share of the image, and aerial footage is where it is small.
RELATIVE_SIZE_BIN_EDGES = (2.0, 5.0, 10.0)


def target_size_px(gt: np.ndarray) -> float:
    """A sequence's typical target size: the median of sqrt(w * h) over its visible boxes."""
    gt = np.asarray(gt, float).reshape(-1, 4)
    visible = (gt[:, 2] > 0) & (gt[:, 3] > 0)
    if not visible.any():
        raise InvalidBoxError("no visible ground-truth box: the target size is undefined")
    return float(np.median(np.sqrt(gt[visible, 2] * gt[visible, 3])))


def size_bin_label(size: float, edges: tuple[float, ...] = SIZE_BIN_EDGES) -> str:
    """``"<8"``, ``"8-16"``, ..., ``">=32"`` for the default edges."""
    if size < edges[0]:
        return f"<{edges[0]:g}"
    for lo, hi in zip(edges, edges[1:]):
        if size < hi:
            return f"{lo:g}-{hi:g}"
    return f">={edges[-1]:g}"


def hidden_spans(valid: np.ndarray, min_frames: int = 3) -> list[tuple[int, int]]:
    """``[start, end)`` of each run of at least ``min_frames`` frames whose target is not visible
    (``valid`` False: out of view, fully occluded, no box). Frame 0 (the tracker's init) never starts one."""
    if min_frames < 1:
        raise InvalidBoxError(f"min_frames must be >= 1, got {min_frames}")
    hidden = ~np.asarray(valid, bool).reshape(-1)
    hidden[:1] = False
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hidden.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_frames]


def reacquisition(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, min_hidden: int = 3, within: int = 30,
                  iou_threshold: float = 0.5) -> dict:
    """How a tracker finds its target again after it was hidden (ours: OTB/pysot score such frames as
    misses or hits but say nothing of recovery). For each hidden span (:func:`hidden_spans`), the frames
    from the target's return until the first frame with IoU > ``iou_threshold``, looked for over the
    ``within`` frames after the return (and before the next span). Returns ``spans``, ``reacquired``
    (how many were found again) and ``frames`` (frames to re-acquire, one per re-acquired span)."""
    iou = overlap_ratio(pred, gt)
    valid = np.asarray(valid, bool).reshape(-1)
    if valid.shape[0] != iou.shape[0]:
        raise InvalidBoxError(f"{valid.shape[0]} visibility flags for {iou.shape[0]} frames; they must match")
    spans = hidden_spans(valid, min_hidden)
    frames = []
    for k, (_, end) in enumerate(spans):
        stop = min(end + within, spans[k + 1][0] if k + 1 < len(spans) else len(iou))
        hits = np.flatnonzero(valid[end:stop] & (iou[end:stop] > iou_threshold))
        if hits.size:
            frames.append(int(hits[0]))
    return {"spans": len(spans), "reacquired": len(frames), "frames": frames}


FAILURE_WITHIN = 30  # frames a lost track has to come back before it counts as a failure (1 s at 30 fps)


def failure_events(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray, within: int = FAILURE_WITHIN) -> list[int]:
    """Frames where a track fails (ours, in the spirit of VOT's failures without its re-initialization): the
    IoU with a visible target falls from above 0 to 0 and stays 0 over the next ``within`` frames that have a
    visible target. Frames without one are skipped (a hidden target is not the tracker's failure); frame 0 is
    the init. One bad frame that ends a track counts once, however long the track stays lost."""
    if within < 1:
        raise InvalidBoxError(f"within must be >= 1, got {within}")
    iou = overlap_ratio(pred, gt)
    valid = np.asarray(valid, bool).reshape(-1)
    if valid.shape[0] != iou.shape[0]:
        raise InvalidBoxError(f"{valid.shape[0]} visibility flags for {iou.shape[0]} frames; they must match")
    frames = np.flatnonzero(valid)
    frames = frames[frames > 0]
    hit = iou[frames] > 0
    events, on = [], True  # the init box is on the target
    for k, frame in enumerate(frames):
        if on and not hit[k] and not hit[k + 1:k + 1 + within].any():
            events.append(int(frame))
        on = bool(hit[k])
    return events


def scores_by_visibility(per_sequence: list[dict]) -> dict[str, dict]:
    """Mean AUC of the sequences whose target is hidden for a while (entries with ``hidden_spans`` > 0)
    and of the others, with their counts, and over the hidden spans how many were re-acquired
    (``reacquired_fraction``) and the median frames it took. Entries need ``auc``, ``hidden_spans``,
    ``reacquired`` and ``reacquire_frames``; groups without sequences are left out."""
    groups = {"hidden": [s for s in per_sequence if s["hidden_spans"] > 0],
              "always_visible": [s for s in per_sequence if s["hidden_spans"] == 0]}
    out = {k: {"sequences": len(v), "auc": float(np.mean([s["auc"] for s in v]))} for k, v in groups.items() if v}
    if "hidden" in out:
        spans = sum(s["hidden_spans"] for s in groups["hidden"])
        found = [f for s in groups["hidden"] for f in s["reacquire_frames"]]
        out["hidden"].update(spans=spans, reacquired_fraction=sum(s["reacquired"] for s in groups["hidden"]) / spans,
                             median_frames_to_reacquire=float(np.median(found)) if found else float("nan"))
    return out


def scores_by_size(per_sequence: list[dict], edges: tuple[float, ...] = SIZE_BIN_EDGES,
                   key: str = "target_size_px") -> dict[str, dict]:
    """Mean AUC / precision of the sequences in each target-size bin (by ``key``: ``target_size_px``, or
    ``target_size_percent`` with :data:`RELATIVE_SIZE_BIN_EDGES`), with their count; bins without sequences are
    left out. Entries need ``auc``, ``precision`` and ``key``."""
    bins: dict[str, list[dict]] = {}
    for s in sorted(per_sequence, key=lambda s: s[key]):
        bins.setdefault(size_bin_label(s[key], edges), []).append(s)
    return {label: {"sequences": len(v), "auc": float(np.mean([s["auc"] for s in v])),
                    "precision": float(np.mean([s["precision"] for s in v]))} for label, v in bins.items()}


def paired_auc_difference(a: dict[str, float], b: dict[str, float]) -> dict:
    """Tracker A against tracker B on the same sequences (name -> AUC each): the mean of the
    per-sequence differences A - B, its standard error, and how many sequences A wins, loses and ties
    (within 1e-9). Paired, because both ran on the same frames: a sequence that is hard for both
    cancels out, so the spread says how far a gap between two trackers is more than the chaos of
    single runs (selection/ship_check.py compares such gaps)."""
    if set(a) != set(b):
        raise InvalidBoxError(f"the two trackers were scored on different sequences: only in A {sorted(set(a) - set(b))}, "
                              f"only in B {sorted(set(b) - set(a))}")
    if not a:
        raise InvalidBoxError("no sequences to compare")
    d = np.array([a[k] - b[k] for k in sorted(a)], float)
    return {"mean": float(d.mean()), "sem": float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0,
            "wins": int((d > 1e-9).sum()), "losses": int((d < -1e-9).sum()), "ties": int((np.abs(d) <= 1e-9).sum()),
            "sequences": len(d)}
