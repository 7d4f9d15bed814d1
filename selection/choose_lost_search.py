#!/usr/bin/env python
"""Choose a model's lost-target search from ``ntc_ablation.py --lost-searches --sweep-only`` reports on
validation sets: the arm with the best mean AUC over the sets, among the
arms whose score on the guard set (dev/ with restarts: the steadiest read) is within ``--tolerance`` of
holding still (1:1:0). Prints the chosen arm (growth:max_scale:delay[:reacquire[:scan[:coast]]]) and writes the table.
``--sweep lost_threshold --baseline T`` chooses the lost threshold the same way from ``--lost-thresholds``
reports, the guard bounded by threshold T's score (chosen on dev/ one pass alone, the threshold had been
3-5 points from what the synthetic validation sets preferred).
``--incumbent ARM --margin M`` keeps ARM (the shipped file's stored setting)
unless the best eligible arm's mean beats ARM's mean by more than M: an arg max over many arms whose means
differ by less than one training run's replicate noise picks noise, and that choice had cost 5 points on dev/.

    python selection/choose_lost_search.py devr5=a.json dark0=b.json synthval=c.json \
        [--guard devr5] [--tolerance 1.0] [--sweep lost_search|lost_threshold] [--baseline ARM] \
        [--incumbent ARM --margin 1.0] [--table out.txt]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HOLD_STILL = "1:1:0"


def mean_auc(sweeps: dict[str, dict[str, float]], arm: str) -> float:
    return sum(s[arm] for s in sweeps.values()) / len(sweeps)


def choose_lost_search(sweeps: dict[str, dict[str, float]], guard: str, tolerance: float,
                       baseline: str = HOLD_STILL, incumbent: str | None = None, margin: float = 0.0) -> str:
    """``sweeps`` maps set name -> {arm: AUC}; every set must score the same arms, ``baseline`` (the arm
    the guard set bounds the choice by: hold-still for the search) among them. Ties go to the earlier arm
    in the guard set's order. An ``incumbent`` arm within the guard's bound is kept unless the best
    eligible arm's mean is more than ``margin`` above its own."""
    arms = list(sweeps[guard])
    if any(set(s) != set(arms) for s in sweeps.values()):
        raise ValueError(f"the sets score different arms: { {k: sorted(v) for k, v in sweeps.items()} }")
    if baseline not in arms:
        raise ValueError(f"the baseline arm {baseline} must be one of the arms, got {arms}")
    if incumbent is not None and incumbent not in arms:
        raise ValueError(f"the incumbent arm {incumbent} must be one of the arms, got {arms}")
    if margin < 0:
        raise ValueError(f"the margin must be >= 0, got {margin}")
    floor = sweeps[guard][baseline] - tolerance
    eligible = [a for a in arms if sweeps[guard][a] >= floor]
    best = max(eligible, key=lambda a: mean_auc(sweeps, a))
    if incumbent in eligible and mean_auc(sweeps, best) - mean_auc(sweeps, incumbent) <= margin:
        return incumbent
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reports", nargs="+", help="NAME=ntc_ablation.json, one per validation set")
    ap.add_argument("--guard", default="devr5", help="the set whose hold-still score bounds the choice")
    ap.add_argument("--tolerance", type=float, default=1.0)
    ap.add_argument("--sweep", choices=("lost_search", "lost_threshold"), default="lost_search",
                    help="which sweep of the reports to choose from")
    ap.add_argument("--baseline", help=f"the arm the guard bounds the choice by (default {HOLD_STILL} for "
                    "lost_search; required for lost_threshold, e.g. the stored threshold)")
    ap.add_argument("--incumbent", help="the arm kept unless beaten on the mean by more than --margin "
                    "(the stored setting, e.g. 1.5:3:10 or 0.1)")
    ap.add_argument("--margin", type=float, default=1.0, help="with --incumbent: the mean AUC gain "
                    "another arm needs (default 1.0)")
    ap.add_argument("--table", help="also write the table here")
    args = ap.parse_args(argv)
    if args.sweep == "lost_threshold" and args.baseline is None:
        ap.error("--sweep lost_threshold needs --baseline (the threshold the guard set bounds the choice by)")
    baseline = HOLD_STILL if args.baseline is None else args.baseline
    key = f"{args.sweep}_sweep"
    sweeps, thresholds = {}, set()
    for item in args.reports:
        name, sep, path = item.partition("=")
        if not sep:
            ap.error(f"{item!r} is not NAME=PATH")
        try:
            rep = json.loads(Path(path).read_text())
            sweeps[name] = rep[key]
        except (OSError, ValueError, KeyError) as exc:
            ap.error(f"{path}: not an ntc_ablation.py report with a {key} ({exc})")
        thresholds.add(rep.get("lost_threshold"))
    if args.guard not in sweeps:
        ap.error(f"--guard {args.guard!r} is not one of {sorted(sweeps)}")
    try:
        chosen = choose_lost_search(sweeps, args.guard, args.tolerance, baseline, args.incumbent, args.margin)
    except ValueError as exc:
        ap.error(str(exc))
    names = list(sweeps)
    lines = [f"{arm} {' / '.join(names)} {[sweeps[n][arm] for n in names]} "
             f"mean {mean_auc(sweeps, arm):.2f}" for arm in sweeps[args.guard]]
    held = f"lost threshold {sorted(thresholds, key=str)}; " if args.sweep == "lost_search" else ""
    kept = f"; incumbent {args.incumbent} unless beaten by > {args.margin:g}" if args.incumbent else ""
    lines.append(f"{held}guard {args.guard} within {args.tolerance:g} of {baseline}{kept}; chosen {chosen}")
    if args.table:
        Path(args.table).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:-1]), file=sys.stderr)
    print(chosen)
    return 0


if __name__ == "__main__":
    sys.exit(main())
