#!/usr/bin/env python
"""Choose a model's lost-target search from ``ntc_ablation.py --lost-searches --sweep-only`` reports on
validation sets (ship_rule_session6.txt rule 1): the arm with the best mean AUC over the sets, among the
arms whose score on the guard set (dev/ with restarts: the steadiest read) is within ``--tolerance`` of
holding still (1:1:0). Prints the chosen arm (growth:max_scale:delay[:reacquire[:scan]]) and writes the table.

    python benchmarks/choose_lost_search.py devr5=a.json dark0=b.json synthval=c.json \
        [--guard devr5] [--tolerance 1.0] [--table out.txt]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HOLD_STILL = "1:1:0"


def choose_lost_search(sweeps: dict[str, dict[str, float]], guard: str, tolerance: float) -> str:
    """``sweeps`` maps set name -> {arm: AUC}; every set must score the same arms, hold-still among them.
    Ties go to the earlier arm in the guard set's order."""
    arms = list(sweeps[guard])
    if any(set(s) != set(arms) for s in sweeps.values()):
        raise ValueError(f"the sets score different arms: { {k: sorted(v) for k, v in sweeps.items()} }")
    if HOLD_STILL not in arms:
        raise ValueError(f"hold-still ({HOLD_STILL}) must be one of the arms, got {arms}")
    floor = sweeps[guard][HOLD_STILL] - tolerance
    eligible = [a for a in arms if sweeps[guard][a] >= floor]
    return max(eligible, key=lambda a: sum(s[a] for s in sweeps.values()) / len(sweeps))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("reports", nargs="+", help="NAME=ntc_ablation.json, one per validation set")
    ap.add_argument("--guard", default="devr5", help="the set whose hold-still score bounds the choice")
    ap.add_argument("--tolerance", type=float, default=1.0)
    ap.add_argument("--table", help="also write the table here")
    args = ap.parse_args(argv)
    sweeps, thresholds = {}, set()
    for item in args.reports:
        name, sep, path = item.partition("=")
        if not sep:
            ap.error(f"{item!r} is not NAME=PATH")
        try:
            rep = json.loads(Path(path).read_text())
            sweeps[name] = rep["lost_search_sweep"]
        except (OSError, ValueError, KeyError) as exc:
            ap.error(f"{path}: not an ntc_ablation.py report with a lost_search_sweep ({exc})")
        thresholds.add(rep.get("lost_threshold"))
    if args.guard not in sweeps:
        ap.error(f"--guard {args.guard!r} is not one of {sorted(sweeps)}")
    try:
        chosen = choose_lost_search(sweeps, args.guard, args.tolerance)
    except ValueError as exc:
        ap.error(str(exc))
    names = list(sweeps)
    lines = [f"{arm} {' / '.join(names)} {[sweeps[n][arm] for n in names]} "
             f"mean {sum(sweeps[n][arm] for n in names) / len(names):.2f}" for arm in sweeps[args.guard]]
    lines.append(f"lost threshold {sorted(thresholds, key=str)}; guard {args.guard} within {args.tolerance:g} "
                 f"of {HOLD_STILL}; chosen {chosen}")
    if args.table:
        Path(args.table).write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:-1]), file=sys.stderr)
    print(chosen)
    return 0


if __name__ == "__main__":
    sys.exit(main())
