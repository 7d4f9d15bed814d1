#!/usr/bin/env python
"""Judge a candidate against the shipped model from the per-set reports ``selection/candidate.sh`` writes
(``report_<set>.json``, each made with ``--against`` the shipped int8 file). Speed is a separate fps.py run.

    python selection/ship_check.py results/candidates --name NAME [--shipped NAME] [--drift-sets dev,synth]
                                   [--json out.json]

The criteria, each printed with its figures:
(i) floors: dev/ AUC at least DEV_FLOOR, and the mean over the darkened sets at least NanoTrack's;
(ii) no set worse than the shipped file beyond noise (paired per-sequence AUC, SE_FACTOR standard errors);
(iii) the four kinds of set together (dev/, dev/ with restarts, darkened, synthetic) no worse than TOGETHER_FLOOR;
(iv) the int8 graph's AUC drift from its fp32 graph within DRIFT_BOUND on every drift set;
(v) with ``--vanish``: the target's loss is reported (the shipped-model test's vanish scene passes, and over the
    probe's other scenes matched by seed, the losses against the shipped file may outnumber the wins by at most
    SE_FACTOR * sqrt(losses + wins): a sign test; ``--vanish-rule rate`` compares pass rates instead).

``--shipped`` names the shipped int8 file's result folder the reports were made ``--against``. ``--drift-sets``
names the sets the drift is read on (default dev/ one pass and synthetic; ``dev_r20`` reads dev/ with 20
restarts, the steadier read: one pass over a few sequences is chaotic, and at 5 restarts the spread of chaotic
runs still swamps the quantization error). A drift-only set (``dev_r20``, ``heldout``) is read for the drift
and nothing else: it holds only the candidate's own files, so the shipped file and NanoTrack need no runs on it.

Prints which int8 recipe (dynamic ``-int8``, ``-int8gates`` with the AKTG's MatMuls in fp32, ``-int8pc`` with
per-channel weight scales, or ``-int8head``) it judged.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SHIPPED, PEER = "MATrack-shipped-int8", "NanoTrackV2"
DEV_FLOOR, DRIFT_BOUND, SE_FACTOR, TOGETHER_FLOOR = 0.55, 0.01, 2.0, -0.005
DRIFT_SETS = ("dev", "synth")
DRIFT_ONLY_SETS = ("dev_r20", "heldout")  # read for rule (iv) only: not paired against the shipped file, no floors


def drift(reports: dict, int8: str, fp32: str, sets: tuple[str, ...] = DRIFT_SETS) -> dict[str, float]:
    """int8 minus fp32 AUC on ``sets`` (the int8 drift)."""
    return {s: reports[s][int8]["auc"] - reports[s][fp32]["auc"] for s in sets}


def pick_recipe(reports: dict, fp32: str, sets: tuple[str, ...] = DRIFT_SETS) -> str:
    """The recipe whose |drift| is within the bound on every drift set, in this order: the AKTG in fp32, all
    MatMuls dynamic, all MatMuls with per-channel weight scales, the static head; else the one with the
    smallest largest |drift|."""
    recipes = [f"{fp32}-int8gates", f"{fp32}-int8", f"{fp32}-int8pc", f"{fp32}-int8head"]
    worst = {r: max(abs(v) for v in drift(reports, r, fp32, sets).values()) for r in recipes if r in reports["dev"]}
    within = [r for r in worst if worst[r] <= DRIFT_BOUND]
    return within[0] if within else min(worst, key=worst.get)


def says_lost(vanish: dict[str, dict], cand: str, shipped: str) -> dict:
    """Criterion (v) on vanish_probe.py rows by name: the candidate passes the test's scene, and on the other
    scenes whose target it followed until it left, passes at a rate no lower than the shipped file's."""
    missing = [n for n in (cand, shipped) if n not in vanish]
    if missing:
        raise ValueError(f"vanish probe rows {missing} missing: expected rows named {cand} and {shipped}")
    c, s = vanish[cand]["more_scenes"], vanish[shipped]["more_scenes"]
    return {"test_scene_passed": vanish[cand]["test_scene_passed"], "passed": c["passed"], "followed": c["followed"],
            "pass_rate": c["pass_rate"], "shipped_pass_rate": s["pass_rate"],
            "holds": bool(vanish[cand]["test_scene_passed"] and c["pass_rate"] >= s["pass_rate"])}


def vanish_pairs(cand_row: dict, shipped_row: dict) -> dict:
    """Criterion (v), paired: the probe scenes (every trial after the test scene's) matched by
    seed; over those both files followed, losses (shipped passed, candidate failed) and wins (the reverse)."""
    shipped = {t["seed"]: t for t in shipped_row["trials"][1:]}
    both = [(t, shipped[t["seed"]]) for t in cand_row["trials"][1:]
            if t["seed"] in shipped and t["followed"] and shipped[t["seed"]]["followed"]]
    losses = sum(s["passed"] and not c["passed"] for c, s in both)
    wins = sum(c["passed"] and not s["passed"] for c, s in both)
    bound = SE_FACTOR * (losses + wins) ** 0.5
    return {"both_followed": len(both), "losses": losses, "wins": wins, "bound": bound, "within": losses - wins <= bound}


def says_lost_paired(vanish: dict[str, dict], cand: str, shipped: str) -> dict:
    """Criterion (v), paired form: the test's scene passes, and the paired probe scenes show no loss
    beyond noise (``vanish_pairs``)."""
    out = says_lost(vanish, cand, shipped)
    pairs = vanish_pairs(vanish[cand], vanish[shipped])
    return out | pairs | {"holds": bool(vanish[cand]["test_scene_passed"] and pairs["within"])}


VANISH_RULES = {"paired": says_lost_paired, "rate": says_lost}


def judge(reports: dict[str, dict], fp32: str, dark_sets: list[str], shipped: str = SHIPPED,
          drift_sets: tuple[str, ...] = DRIFT_SETS, vanish: dict[str, dict] | None = None,
          vanish_rule: str = "paired") -> dict:
    """``reports``: set name -> report JSON (AUC in [0, 1]); sets dev, dev_r5, the dark sets and synth; the
    drift is read on ``drift_sets``. Returns each criterion's figures and verdict. Criterion (i) reads the
    darkened floor on the mean over ``dark_sets`` (one seed alone singles out whichever seed came first)."""
    if vanish_rule not in VANISH_RULES:
        raise ValueError(f"vanish rule {vanish_rule!r}: expected one of {sorted(VANISH_RULES)}")
    unknown = [s for s in drift_sets if s not in reports]
    if unknown or not drift_sets:
        raise ValueError(f"drift sets {list(drift_sets)}: expected some of {sorted(reports)}")
    cand = pick_recipe(reports, fp32, drift_sets)
    rule_sets = [s for s in reports if s not in DRIFT_ONLY_SETS]
    auc = {s: reports[s][cand]["auc"] for s in rule_sets}
    peer = {s: reports[s][PEER]["auc"] for s in rule_sets}
    paired = {s: reports[s][cand]["paired"] for s in rule_sets}
    if any(p["against"] != shipped for p in paired.values()):
        raise ValueError(f"every report must be made with --against {shipped}")
    dark_mean = sum(auc[s] for s in dark_sets) / len(dark_sets)
    peer_dark_mean = sum(peer[s] for s in dark_sets) / len(dark_sets)
    floors = {"dev": auc["dev"] >= DEV_FLOOR, "dark_mean": dark_mean >= peer_dark_mean}
    beyond_noise = {s: p["mean"] > -SE_FACTOR * p["sem"] for s, p in paired.items()}
    dark_gap = sum(paired[s]["mean"] for s in dark_sets) / len(dark_sets)
    together = (paired["dev"]["mean"] + paired["dev_r5"]["mean"] + dark_gap + paired["synth"]["mean"]) / 4
    d = drift(reports, cand, fp32, drift_sets)
    rules = {"i_floors": all(floors.values()), "ii_no_set_worse_beyond_noise": all(beyond_noise.values()),
             "iii_together_no_worse": together >= TOGETHER_FLOOR,
             "iv_drift_within_bound": all(abs(v) <= DRIFT_BOUND for v in d.values())}
    lost = VANISH_RULES[vanish_rule](vanish, cand, shipped) if vanish is not None else None
    if lost is not None:
        rules["v_says_lost"] = lost["holds"]
    return {"recipe": cand, "vanish": lost, "auc": auc, "peer_auc": peer, "dark_mean": dark_mean,
            "peer_dark_mean": peer_dark_mean, "floors": floors, "paired": paired, "beyond_noise": beyond_noise, "together": together,
            "drift": d, "rules": rules, "ships_on_accuracy": all(rules.values())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", help="the RESULTS folder of candidate.sh")
    ap.add_argument("--name", required=True, help="the NAME given to candidate.sh")
    ap.add_argument("--shipped", default=SHIPPED, help="the shipped int8 file's result name")
    ap.add_argument("--drift-sets", default=",".join(DRIFT_SETS),
                    help="comma-separated sets the int8 drift is read on (of dev, dev_r5, dev_r20, heldout, dark_sN, synth)")
    ap.add_argument("--vanish", help="selection/vanish_probe.py --json output with rows named as the results")
    ap.add_argument("--vanish-rule", choices=sorted(VANISH_RULES), default="paired",
                    help="criterion (v)'s form: paired scenes, a sign test, or the pass rate")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    res = Path(args.results)
    vanish = None
    if args.vanish:
        try:
            vanish = {r["name"]: r for r in json.loads(Path(args.vanish).read_text())["rows"]}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            ap.error(f"--vanish {args.vanish}: expected vanish_probe.py --json output with --names ({exc})")
    files = sorted(res.glob(f"report_{args.name}_*.json"))
    reports = {f.stem.removeprefix(f"report_{args.name}_"): json.loads(f.read_text()) for f in files}
    dark_sets = sorted(s for s in reports if s.startswith("dark_s"))
    missing = {"dev", "dev_r5", "synth"} - set(reports)
    if missing or not dark_sets:
        ap.error(f"{res}: missing report_{args.name}_<set>.json for {sorted(missing) or 'the darkened sets'}")
    try:
        out = judge(reports, f"MATrack-{args.name}", dark_sets, args.shipped,
                    tuple(s for s in args.drift_sets.split(",") if s), vanish, args.vanish_rule)
    except (KeyError, ValueError) as exc:
        ap.error(f"{res}: {exc}")
    print(f"recipe {out['recipe']}  (drift " + ", ".join(f"{s} {100 * v:+.1f}" for s, v in out["drift"].items()) + ")")
    for s, p in out["paired"].items():
        print(f"{s:8s} AUC {100 * out['auc'][s]:5.1f} (NanoTrack {100 * out['peer_auc'][s]:5.1f})  vs shipped "
              f"{100 * p['mean']:+5.1f} ± {100 * p['sem']:.1f}  {'ok' if out['beyond_noise'][s] else 'WORSE'}")
    print(f"dark mean {100 * out['dark_mean']:.1f} (NanoTrack {100 * out['peer_dark_mean']:.1f}); "
          f"together {100 * out['together']:+.2f}")
    if out["vanish"]:
        v = out["vanish"]
        print(f"vanish: test scene {'passed' if v['test_scene_passed'] else 'FAILED'}; {v['passed']} of {v['followed']} "
              f"followed targets passed ({100 * v['pass_rate']:.0f}%; shipped {100 * v['shipped_pass_rate']:.0f}%)")
        if "losses" in v:
            print(f"vanish, paired over {v['both_followed']} scenes both followed: {v['losses']} lost, {v['wins']} won "
                  f"(losses - wins may reach {v['bound']:.1f})")
    for rule, ok in out["rules"].items():
        print(f"{rule}: {'holds' if ok else 'FAILS'}")
    print(f"ships on accuracy: {out['ships_on_accuracy']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
