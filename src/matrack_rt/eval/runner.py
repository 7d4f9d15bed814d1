"""OPE runner and report: run a tracker over a dataset, write pysot-style result files, score them.

Results: ``<results>/<dataset>/<tracker>/<seq>.txt`` (one ``x,y,w,h`` per frame, comma separated; the
first line is the given box) and ``<seq>_time.txt`` (seconds per frame). A sequence whose result
file exists is skipped, so an interrupted run resumes. Files are written whole or not at all.
With ``restarts`` K > 1 (temporal robustness, ``datasets.restart_segments``) the results go to
``<results>/<dataset>_restarts<K>/<tracker>/<seq>@<start>.txt``, one file per segment.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatasetError
from .datasets import Sequence, load_dataset, read_boxes, restart_segments
from .metrics import (
    FAILURE_WITHIN, RELATIVE_SIZE_BIN_EDGES, dataset_scores, failure_events, mean_of_runs, ope_scores,
    paired_auc_difference, reacquisition, scores_by_size, scores_by_visibility, target_size_px,
)
from .trackers import TrackerSpec


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def run_sequence(tracker, seq: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) and per-frame seconds (N,) of one tracker on one sequence (OPE: init on frame 0)."""
    if not seq.valid_mask()[0]:
        raise DatasetError(f"sequence {seq.name!r}: the first frame has no valid box to start from")
    boxes = np.zeros((len(seq), 4))
    times = np.zeros(len(seq))
    for i, path in enumerate(seq.frames):
        frame = cv2.imread(path, cv2.IMREAD_COLOR)
        if frame is None:
            raise DatasetError(f"cannot read frame {path}")
        t0 = time.perf_counter()
        if i == 0:
            tracker.init(frame, seq.ground_truth[0])
            boxes[0] = seq.ground_truth[0]
        else:
            out = tracker.track(frame)
            boxes[i] = out.box if hasattr(out, "box") else out
        times[i] = time.perf_counter() - t0
    return boxes, times


def _run_one(spec: TrackerSpec, seq: Sequence, out_dir: str, threads: int) -> str:
    if threads:
        cv2.setNumThreads(threads)
    tracker = spec.build()
    boxes, times = run_sequence(tracker, seq)
    out = Path(out_dir)
    _atomic_write(out / f"{seq.name}_time.txt", "\n".join(f"{t:.6f}" for t in times) + "\n")
    _atomic_write(out / f"{seq.name}.txt", "\n".join(",".join(f"{v:.4f}" for v in b) for b in boxes) + "\n")
    return seq.name


def results_folder(results: str | Path, dataset: str, restarts: int = 1) -> Path:
    """``<results>/<dataset>`` for OPE, ``<results>/<dataset>_restarts<K>`` for K restarts."""
    return Path(results) / (dataset if restarts == 1 else f"{dataset}_restarts{restarts}")


def run_dataset(spec: TrackerSpec, dataset: str, root: str | Path, results: str | Path,
                sequences: list[str] | None = None, workers: int = 1, progress: bool = True,
                restarts: int = 1) -> Path:
    """Run ``spec`` on every (remaining) sequence, or on each sequence's ``restarts`` segments;
    returns the tracker's result folder."""
    seqs = [seg for s in load_dataset(dataset, root, sequences) for seg in restart_segments(s, restarts)]
    out = results_folder(results, dataset, restarts) / spec.display_name
    out.mkdir(parents=True, exist_ok=True)
    todo = [s for s in seqs if not (out / f"{s.name}.txt").is_file()]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(seqs), initial=len(seqs) - len(todo), desc=f"{spec.display_name} on {dataset}", unit="seq")
    if workers <= 1:
        for s in todo:
            _run_one(spec, s, str(out), 0)
            if bar:
                bar.update()
    else:
        threads = max(1, (os.cpu_count() or 1) // workers)
        spec_w = dataclasses.replace(spec, threads=threads if spec.kind == "matrack" else 0)
        # spawn, not fork: a forked child inherits onnxruntime/torch thread pools mid-state and can
        # deadlock (seen in CI after the parent had run sessions)
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_run_one, spec_w, s, str(out), threads) for s in todo]
            for f in as_completed(futures):
                f.result()
                if bar:
                    bar.update()
    if bar:
        bar.close()
    return out


def frame_side(seq: Sequence) -> float:
    """sqrt(W * H) of the sequence's frames (its first frame read), what a relative target size is a share of."""
    first = cv2.imread(seq.frames[0], cv2.IMREAD_UNCHANGED)
    if first is None:
        raise DatasetError(f"cannot read frame {seq.frames[0]}")
    return float(np.sqrt(first.shape[0] * first.shape[1]))


def score_results(result_dir: str | Path, seqs: list[Sequence], restarts: int = 1) -> dict:
    """Dataset scores of one tracker's result folder (missing sequences are an error), with FPS
    from the time files when present (frames / total seconds, init frame excluded). With restarts,
    a sequence's numbers are the mean over its segments, so every sequence still weighs the same
    and ``auc_sem`` stays a spread over sequences."""
    result_dir = Path(result_dir)
    per_seq, frames, seconds = [], 0, 0.0
    for seq in seqs:
        per_segment, segment_back, segment_failures = [], [], []
        for s in restart_segments(seq, restarts):
            path = result_dir / f"{s.name}.txt"
            if not path.is_file():
                raise DatasetError(f"no result for sequence {s.name!r} in {result_dir}")
            pred = read_boxes(path)
            if len(pred) != len(s):
                raise DatasetError(f"{path}: {len(pred)} boxes for {len(s)} frames")
            per_segment.append(ope_scores(pred, s.ground_truth))
            segment_back.append(reacquisition(pred, s.ground_truth, s.valid_mask()))
            segment_failures.append(len(failure_events(pred, s.ground_truth, s.valid_mask())))
            tpath = result_dir / f"{s.name}_time.txt"
            if tpath.is_file():
                t = np.loadtxt(tpath, ndmin=1)
                frames += len(t) - 1
                seconds += float(t[1:].sum())
        per_seq.append(mean_of_runs(per_segment))
        size = target_size_px(seq.ground_truth)
        per_seq[-1].update(name=seq.name, target_size_px=size, target_size_percent=100 * size / frame_side(seq),
                           hidden_spans=sum(b["spans"] for b in segment_back),
                           reacquired=sum(b["reacquired"] for b in segment_back),
                           reacquire_frames=[f for b in segment_back for f in b["frames"]],
                           failures=float(np.mean(segment_failures)))
    scores = dataset_scores(per_seq)
    scores["per_sequence"] = [{k: s[k] for k in ("name", "auc", "precision", "norm_precision", "target_size_px",
                                                 "target_size_percent", "hidden_spans", "reacquired", "failures")}
                              for s in per_seq]
    # failure events (metrics.failure_events), per sequence the mean over its restart segments
    scores["failures"] = {"total": float(sum(s["failures"] for s in per_seq)), "within_frames": FAILURE_WITHIN,
                          "sequences_with_failures": sum(s["failures"] > 0 for s in per_seq)}
    scores["by_target_size"] = scores_by_size(per_seq)
    scores["by_relative_size"] = scores_by_size(per_seq, RELATIVE_SIZE_BIN_EDGES, "target_size_percent")
    scores["by_visibility"] = scores_by_visibility(per_seq)
    scores["fps"] = frames / seconds if seconds > 0 else float("nan")
    scores["sequences"] = len(seqs)
    scores["restarts"] = restarts
    return scores


def report(results: str | Path, dataset: str, root: str | Path, sequences: list[str] | None = None,
           trackers: list[str] | None = None, restarts: int = 1) -> dict[str, dict]:
    """Scores of every tracker folder under ``<results>/<dataset>/`` (ours and others' raw results),
    or under ``<results>/<dataset>_restarts<K>/``."""
    seqs = load_dataset(dataset, root, sequences)
    base = results_folder(results, dataset, restarts)
    if not base.is_dir():
        raise DatasetError(f"no results for dataset {dataset!r} with restarts={restarts} under {results} "
                           f"(expected {base})")
    names = trackers or sorted(p.name for p in base.iterdir() if p.is_dir())
    return {name: score_results(base / name, seqs, restarts) for name in names}


def format_table(dataset: str, table: dict[str, dict]) -> str:
    """The paper's columns (x100), one row per tracker."""
    restarts = max((s.get("restarts", 1) for s in table.values()), default=1)
    lines = [f"{dataset}" + (f" ({restarts} restarts per sequence)" if restarts > 1 else ""), f"{'Tracker':<26}{'P':>7}{'P_norm':>8}{'AUC':>7}{'±SEM':>7}{'FPS':>11}"]
    for name, s in sorted(table.items(), key=lambda kv: -kv[1]["auc"]):
        lines.append(f"{name:<26}{100 * s['precision']:>7.1f}{100 * s['norm_precision']:>8.1f}"
                     f"{100 * s['auc']:>7.1f}{100 * s.get('auc_sem', 0.0):>7.1f}{s['fps']:>11.1f}")
    return "\n".join(lines)


def paired_against(table: dict[str, dict], reference: str, replicates: dict[str, list[str]] | None = None
                   ) -> dict[str, dict]:
    """Every other tracker of ``table`` against ``reference``, per-sequence AUC paired
    (:func:`~matrack_rt.eval.metrics.paired_auc_difference`). ``replicates`` maps a name to trackers that
    are runs of one training recipe with other seeds: that name is paired too, with each sequence's AUC
    the mean over its runs (one recipe's read: two runs of one recipe differed by up to 2 points a set)."""
    if reference not in table:
        raise DatasetError(f"--against {reference!r}: no such tracker in these results; they hold {sorted(table)}")
    auc = {n: {s["name"]: s["auc"] for s in t["per_sequence"]} for n, t in table.items()}
    paired = {n: paired_auc_difference(auc[n], auc[reference]) for n in sorted(table) if n != reference}
    for name, members in (replicates or {}).items():
        if name in table:
            raise DatasetError(f"replicates {name!r}: the name is a tracker's of these results; pick another")
        missing = [m for m in members if m not in table]
        if missing or len(members) < 2 or reference in members or len(set(members)) != len(members):
            raise DatasetError(f"replicates {name!r}: expected two or more distinct trackers of these results other "
                               f"than {reference!r}, got {members} (missing: {missing}; they hold {sorted(table)})")
        pooled = {seq: float(np.mean([auc[m][seq] for m in members])) for seq in auc[members[0]]}
        paired[name] = {**paired_auc_difference(pooled, auc[reference]), "replicates": list(members)}
    return paired


def format_paired(reference: str, paired: dict[str, dict]) -> str:
    """AUC difference (x100) against the reference: mean ± standard error, wins / losses / ties."""
    lines = [f"against {reference} (per-sequence AUC, paired)", f"{'Tracker':<30}{'dAUC':>7}{'±SE':>7}{'win/loss/tie':>14}"]
    for n, d in sorted(paired.items(), key=lambda kv: -kv[1]["mean"]):
        if "replicates" in d:  # one recipe's runs, per sequence their mean
            n = f"{n} (mean of {len(d['replicates'])})"
        lines.append(f"{n:<30}{100 * d['mean']:>+7.1f}{100 * d['sem']:>7.1f}{d['wins']:>6}/{d['losses']}/{d['ties']}")
    return "\n".join(lines)


def format_breakdown(table: dict[str, dict]) -> str:
    """AUC (x100) per sequence (with its target size) and per target-size bin, one column per tracker."""
    names = sorted(table, key=lambda n: -table[n]["auc"])
    seqs = sorted(table[names[0]]["per_sequence"], key=lambda s: s["target_size_px"])
    auc = {n: {s["name"]: s["auc"] for s in table[n]["per_sequence"]} for n in names}
    w = {n: max(8, len(n) + 2) for n in names}  # whole names: trackers often share a long prefix
    head = f"{'sequence':<28}{'size px':>8}" + "".join(f"{n:>{w[n]}}" for n in names)
    lines = [head] + [f"{s['name'][:27]:<28}{s['target_size_px']:>8.1f}" + "".join(f"{100 * auc[n][s['name']]:>{w[n]}.1f}" for n in names)
                      for s in seqs]
    if all("failures" in table[n] for n in names):  # failure events: IoU 0 and no recovery within the window
        fails = {n: {s["name"]: s["failures"] for s in table[n]["per_sequence"]} for n in names}
        within = table[names[0]]["failures"]["within_frames"]
        lines.append(f"failures (IoU 0, not back within {within} frames)")
        lines += [f"{s['name'][:27]:<28}{'':>8}" + "".join(f"{fails[n][s['name']]:>{w[n]}.1f}" for n in names)
                  for s in seqs if any(fails[n][s["name"]] for n in names)]
        lines.append(f"{'all sequences':<28}{'':>8}" + "".join(f"{table[n]['failures']['total']:>{w[n]}.1f}" for n in names))
    for key, title, unit in (("by_target_size", "target size bin", " px"),
                             ("by_relative_size", "size, % of the frame's side", "%")):
        if key not in table[names[0]]:
            continue
        lines.append(f"{title:<28}{'seqs':>8}")
        for label, b in table[names[0]][key].items():
            lines.append(f"{label + unit:<28}{b['sequences']:>8}" + "".join(f"{100 * table[n][key][label]['auc']:>{w[n]}.1f}"
                                                                        for n in names))
    vis = {n: table[n].get("by_visibility", {}) for n in names}
    if "hidden" in vis[names[0]]:  # sequences whose target is hidden for a while, and its re-acquisition
        h = vis[names[0]]["hidden"]
        lines.append(f"{'target hidden (AUC)':<28}{h['sequences']:>8}" + "".join(f"{100 * vis[n]['hidden']['auc']:>{w[n]}.1f}" for n in names))
        if "always_visible" in vis[names[0]]:
            lines.append(f"{'always visible (AUC)':<28}{vis[names[0]]['always_visible']['sequences']:>8}"
                         + "".join(f"{100 * vis[n]['always_visible']['auc']:>{w[n]}.1f}" for n in names))
        lines.append(f"{'re-acquired % of spans':<28}{h['spans']:>8}"
                     + "".join(f"{100 * vis[n]['hidden']['reacquired_fraction']:>{w[n]}.1f}" for n in names))
    return "\n".join(lines)


def save_plots(dataset: str, table: dict[str, dict], out_dir: str | Path) -> list[Path]:
    """Success and precision plots as PNG (needs the ``plots`` extra, matplotlib)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .metrics import PRECISION_THRESHOLDS, SUCCESS_THRESHOLDS

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for key, xs, label, fmt in (
        ("success_curve", SUCCESS_THRESHOLDS, "Overlap threshold", "AUC"),
        ("precision_curve", PRECISION_THRESHOLDS, "Location error threshold (px)", "P@20"),
    ):
        fig, ax = plt.subplots(figsize=(5, 4))
        for name, s in sorted(table.items(), key=lambda kv: -kv[1]["auc"]):
            val = s["auc"] if fmt == "AUC" else s["precision"]
            ax.plot(xs, s[key], label=f"{name} [{100 * val:.1f}]")
        ax.set_xlabel(label)
        ax.set_ylabel("Success rate" if fmt == "AUC" else "Precision")
        ax.set_title(f"{dataset}: {'success' if fmt == 'AUC' else 'precision'} plot")
        ax.legend(fontsize=7)
        path = out_dir / f"{dataset}_{key.split('_')[0]}.png"
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths
