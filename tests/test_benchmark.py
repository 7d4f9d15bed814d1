"""benchmarks/fps.py runs and writes its JSON (numbers are measured, never asserted as limits)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_fps_benchmark_writes_json(micro_export, tmp_path):
    _, g1 = micro_export
    out = tmp_path / "fps.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), "--model", str(g1), "--frames", "12",
                        "--warmup", "2", "--threads", "default,1", "--spin", "on,off", "--json", str(out), "--ablations",
                        "--profile", "--backends", "opencv"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert rep["machine"]["cores"] >= 1 and rep["machine"]["onnxruntime"]
    rows = [x for x in rep["results"] if x["variant"] == "fp32" and x["provider"] == "CPUExecutionProvider"]
    assert {(r["threads"], r["spin"]) for r in rows} == {("default", True), ("default", False), (1, True), (1, False)}
    row = next(r for r in rows if r["threads"] == 1 and r["spin"])
    from matrack_rt.session import usable_physical_cores
    assert next(r for r in rows if r["threads"] == "default")["resolved_threads"] == usable_physical_cores()
    assert any(r["provider"] == "opencv" and r["fps"] > 0 for r in rep["results"])
    prof = rep["profile"]["fp32"]
    assert prof["optimized_nodes"] > 10 and 0.99 <= sum(o["share"] for o in prof["top_ops"]) <= 1.0001 or \
        len(prof["top_ops"]) == 12
    nodes = prof["top_nodes"]  # single nodes, heaviest first, each no heavier than its op type's sum
    assert nodes and [x["share"] for x in nodes] == sorted((x["share"] for x in nodes), reverse=True)
    by_op = {o["op"]: o["share"] for o in prof["top_ops"]}
    assert all(x["share"] <= by_op.get(x["op"], 1.0) for x in nodes)
    assert rep["summary"]["tracker_default"]["threads"] == "default"
    for key in ("fps", "p50_ms", "p90_ms", "p99_ms", "graph1_ms", "ntc_ms", "crop_ms", "decode_ms",
                "outside_sessions_fraction"):
        assert row[key] >= 0 or key == "python_other_ms"
    assert row["frames"] == 12 and rep["rounds"] == 5 and len(row["round_fps"]) == 5
    assert row["turn_first_ms"] > 0 and row["fps_turn_rest"] > 0  # 5 turns of 2-3 frames: both parts timed
    assert rep["summary"]["default_vs_best_by_round"]["rounds"] == 5
    assert rep["torch"] and rep["torch"][0]["fps"] > 0
    assert "ort_fp32_vs_torch_eager_threads1" in rep["ratios"]
    assert "graph1_p50_ms_iobinding" in rep["ablations"]


@pytest.mark.parametrize("n, rounds, expected", [(12, 5, [3, 3, 2, 2, 2]), (10, 5, [2] * 5), (3, 1, [3]), (2, 4, [1, 1, 0, 0])])
def test_fps_rounds_split_frames_evenly(n, rounds, expected):
    fps = _fps_module()
    assert fps.chunks(n, rounds) == expected


def test_fps_rows_take_turns_in_a_fresh_order_each_round():
    fps = _fps_module()
    order = []

    class Row:
        def __init__(self, name):
            self.name = name

        def run(self, n):
            order.append((self.name, n))

    rows = [(Row("a"), 8), (Row("b"), 4), (Row("c"), 6), (Row("d"), 8)]
    fps.run_rounds(rows, 4, log=lambda *a, **k: None)
    turns = [order[4 * r:4 * r + 4] for r in range(4)]
    assert all(sorted(name for name, _ in t) == ["a", "b", "c", "d"] for t in turns)  # everyone once a round
    assert sorted(n for name, n in order if name == "c") == [1, 1, 2, 2]  # its frames, split over the rounds
    for r, t in enumerate(turns):
        assert [name for name, _ in t] == ["abcd"[j] for j in fps.turn_order(4, r)]
    before = {}  # a row's predecessors within rounds: not always the same one
    for t in turns:
        for (p, _), (q, _) in zip(t, t[1:]):
            before.setdefault(q, set()).add(p)
    assert max(len(v) for v in before.values()) >= 2


@pytest.mark.parametrize("turns, first_ms, rest_ms", [
    ([[0.009, 0.005, 0.005], [0.011, 0.005, 0.006]], 10.0, 5.25),  # the first frame of each turn pays the switch
    ([[0.004], [0.006]], 5.0, None),                               # one-frame turns: nothing but first frames
    ([[0.002, 0.004, 0.006, 0.008]], 2.0, 6.0),
])
def test_fps_rows_time_each_turns_first_frame_apart(turns, first_ms, rest_ms):
    fps = _fps_module()
    script = iter(t for turn in turns for t in turn)

    class ScriptedRow(fps.ClipRow):  # a row whose frames take the scripted times, in order
        def init(self):
            pass

        def track_one(self, frame, record):
            return next(script) if record else 0.0

    row = ScriptedRow(frames=list(range(10)), box=(0, 0, 1, 1), warmup=2)
    for turn in turns:
        row.run(len(turn))
    r = row.result()
    assert r["turn_first_ms"] == pytest.approx(first_ms)
    assert r["frames"] == sum(map(len, turns))
    if rest_ms is None:
        assert r["turn_rest_ms"] is None and r["fps_turn_rest"] is None
    else:
        assert r["turn_rest_ms"] == pytest.approx(rest_ms) and r["fps_turn_rest"] == pytest.approx(1000 / rest_ms)


@pytest.mark.parametrize("n, rounds, cost_a, cost_b", [(10, 5, 0.01, 0.02), (7, 3, 0.004, 0.001), (4, 4, 0.5, 0.5)])
def test_fps_side_by_side_alternates_the_calls_and_times_each(monkeypatch, n, rounds, cost_a, cost_b):
    fps = _fps_module()
    clock, order = [0.0], []

    class FakeTime:  # each call advances the clock by its own cost; a settle pause is not timed
        perf_counter = staticmethod(lambda: clock[0])
        sleep = staticmethod(lambda s: clock.__setitem__(0, clock[0] + 100.0))

    monkeypatch.setattr(fps, "time", FakeTime)

    def call(name, cost):
        def run():
            order.append(name)
            clock[0] += cost
        return run

    out = fps.side_by_side({"a": call("a", cost_a), "b": call("b", cost_b)}, n, rounds, settle_s=0.1)
    assert order.count("a") == order.count("b") == n
    plan = fps.chunks(n, rounds)
    seen = 0
    for r in range(rounds):  # round r: the two calls in turn_order(2, r), each plan[r] times in a row
        want = [["a", "b"][j] for j in fps.turn_order(2, r) for _ in range(plan[r])]
        assert order[seen:seen + len(want)] == want
        seen += len(want)
    assert out["a"]["fps"] == pytest.approx(1 / cost_a) and out["b"]["fps"] == pytest.approx(1 / cost_b)
    assert out["a"]["round_fps"] == pytest.approx([1 / cost_a] * rounds)
    assert fps.round_ratio(out["a"], out["b"])["median"] == pytest.approx(cost_b / cost_a)


@pytest.mark.parametrize("n, rounds", [(3, 5), (0, 1), (4, 0)])
def test_fps_side_by_side_refuses_rounds_without_runs(n, rounds):
    with pytest.raises(ValueError, match="at least one run per round"):
        _fps_module().side_by_side({"a": lambda: None}, n, rounds)


@pytest.mark.parametrize("pinned", [1, 2])
def test_fps_rows_run_at_their_own_opencv_thread_count(pinned):
    import cv2

    fps = _fps_module()
    seen = []
    before = cv2.getNumThreads()

    class Row(fps.ClipRow):  # records OpenCV's thread count at every frame it tracks
        def init(self):
            pass

        def track_one(self, frame, record):
            seen.append((self.opencv_threads, cv2.getNumThreads()))
            return 0.001

    pinned_row = type("Pinned", (Row,), {"opencv_threads": pinned})
    try:
        rows = [(Row(list(range(6)), (0, 0, 1, 1), 1), 6), (pinned_row(list(range(6)), (0, 0, 1, 1), 1), 6),
                (Row(list(range(6)), (0, 0, 1, 1), 1), 6)]
        fps.run_rounds(rows, 3, log=lambda *a, **k: None)
    finally:
        cv2.setNumThreads(before)
    assert {want for want, _ in seen} == {pinned, fps.OPENCV_DEFAULT_THREADS}
    assert all(want == got for want, got in seen)  # the pinned row's count never leaks into another row


def test_fps_opencv_dnn_row_pins_its_engines_thread_count(micro_export):
    import cv2

    from matrack_rt.backends import OpenCVDnnBackend

    fps = _fps_module()
    _, g1 = micro_export
    frames = [np.random.default_rng(i).integers(0, 256, (96, 96, 3), dtype=np.uint8) for i in range(4)]
    before = cv2.getNumThreads()
    try:
        row = fps.TrackerRow(OpenCVDnnBackend(g1, threads=1), frames, (30, 30, 20, 20), 1)
        other = fps.TrackerRow(fps.OnnxModel(g1, intra_op_threads=1), frames, (30, 30, 20, 20), 1)
    finally:
        cv2.setNumThreads(before)
    assert row.opencv_threads == 1 and other.opencv_threads == fps.OPENCV_DEFAULT_THREADS


@pytest.mark.parametrize("rows", [2, 5, 17])
def test_fps_turn_order_is_a_permutation_that_changes(rows):
    fps = _fps_module()
    orders = [fps.turn_order(rows, r) for r in range(8)]
    assert all(sorted(o) == list(range(rows)) for o in orders)
    assert len({tuple(o) for o in orders}) > 1
    assert orders[3] == fps.turn_order(rows, 3)  # seeded: the same run orders rows the same way


@pytest.mark.parametrize("a, b, median, lo, hi", [([2, 4, 6], [1, 2, 2], 2.0, 2.0, 3.0), ([1.0], [4.0], 0.25, 0.25, 0.25)])
def test_fps_round_ratio(a, b, median, lo, hi):
    r = _fps_module().round_ratio({"round_fps": a}, {"round_fps": b})
    assert (r["median"], r["min"], r["max"], r["rounds"]) == (median, lo, hi, len(a))
    assert "median_ci95" not in r  # too few rounds for an interval


@pytest.mark.parametrize("ratios, verdict", [
    ([1.30, 1.25, 1.40, 1.28, 1.35, 1.22, 1.31, 1.27], "faster"),   # every round ahead
    ([0.70, 0.80, 0.75, 0.78, 0.72, 0.81, 0.77, 0.74], "slower"),
    ([0.70, 1.30, 0.80, 1.25, 0.95, 1.10, 0.85, 1.20], "within noise"),  # median ~1.0, rounds either side
    ([1.05, 1.05, 1.05, 1.05, 1.05, 1.05], "faster"),  # no spread: the interval is the value itself
])
def test_fps_round_ratio_interval(ratios, verdict):
    fps = _fps_module()
    rng = np.random.default_rng(7)
    b = rng.uniform(100, 300, len(ratios))  # the peer's FPS moves round to round, as on a shared host
    r = fps.round_ratio({"round_fps": list(b * ratios)}, {"round_fps": list(b)})
    lo, hi = r["median_ci95"]
    assert lo <= r["median"] <= hi
    assert min(ratios) - 1e-9 <= lo and hi <= max(ratios) + 1e-9
    assert r["verdict"] == verdict
    assert r == fps.round_ratio({"round_fps": list(b * ratios)}, {"round_fps": list(b)})  # seeded
    if len(set(ratios)) == 1:
        assert hi - lo < 1e-9


def _fps_module():
    return _load_script("fps")


def _load_script(name: str, folder: str = "benchmarks"):
    """A script of benchmarks/ (or selection/) as a module (they are scripts, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_soak_benchmark_writes_windows_and_thread_check(micro_export, tmp_path):
    _, g1 = micro_export
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "soak.py"), "--model", str(g1), "--frames", "60",
                        "--window", "20", "--reinit-every", "25", "--threads", "2", "--thread-frames", "8",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert [w["end_frame"] for w in rep["single"]["windows"]] == [20, 40, 60]
    assert all(w["rss_mb"] > 0 and w["p99_ms"] >= w["p50_ms"] > 0 for w in rep["single"]["windows"])
    assert rep["shared_model_threads"]["threaded_equals_sequential"] is True
    assert rep["shared_model_threads"]["frames"] == 2 * 7


def _ntc_ablation(micro_export, tmp_path, frames, first_seed, *options):
    """ntc_ablation.py on two fresh synthetic sequences: (its JSON report, the dataset root)."""
    from matrack_rt.synth import SceneConfig, write_dataset

    _, g1 = micro_export
    root = tmp_path / "synth"
    write_dataset(root, 2, frames, first_seed, SceneConfig(width=160, height=120, backgrounds="procedural"))
    out = tmp_path / "ntc.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ntc_ablation.py"), str(g1), "--dataset",
                        "synthetic", "--root", str(root), *options, "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(out.read_text()), root


def test_ntc_ablation_reports_both_arms_on_the_same_frames(micro_export, tmp_path):
    rep, _ = _ntc_ablation(micro_export, tmp_path, 15, 1_000_300, "--lost-thresholds", "0,0.2",
                           "--lost-searches", "1:1:0,1.5:2:1")
    assert rep["updates_off"]["updates"] == 0 and rep["updates_off"]["ntc_runs"] == 0
    assert rep["updates_on"]["frames"] == rep["updates_off"]["frames"] == 2 * 14
    assert rep["updates_on"]["ntc_runs"] > 0 and set(rep["lost_threshold_sweep"]) == {"0.0", "0.2"}
    assert set(rep["lost_search_sweep"]) == {"1:1:0", "1.5:2:1"}
    best = max(rep["lost_search_sweep"].values())
    chosen = "{growth:g}:{max_scale:g}:{delay}".format(**rep["lost_search"])
    assert rep["lost_search_sweep"][chosen] == best


def test_ntc_ablation_restarts_run_every_segment(micro_export, tmp_path):
    from matrack_rt.eval.datasets import load_dataset, restart_segments

    rep, root = _ntc_ablation(micro_export, tmp_path, 12, 1_000_310, "--restarts", "3")
    segments = [seg for s in load_dataset("synthetic", root) for seg in restart_segments(s, 3)]
    assert len(segments) > 2  # more runs than sequences
    assert rep["restarts"] == 3
    for arm in ("updates_on", "updates_off"):
        assert rep[arm]["frames"] == sum(len(seg) - 1 for seg in segments)
        assert len(rep[arm]["per_sequence"]) == 2  # still one entry per sequence


@pytest.mark.parametrize("checkpoint, weights, depth, graph1_gflops", [
    (None, "random init", 4, (0.7, 0.9)),  # the edge configuration as it is defined
    # what gpu.sh times by default: the shipped 112 px model (self-attention templates), and its joint-attention
    # teacher (graph 1 runs the blocks on the template tokens too)
    ("checkpoints/matrack_edge.pt", "checkpoints/matrack_edge.pt", 2, (0.15, 0.25)),
    ("checkpoints/matrack_edge_teacher.pt", "checkpoints/matrack_edge_teacher.pt", 2, (0.25, 0.6)),
])
def test_gpu_torch_benchmark_runs_on_cpu_and_writes_rows(tmp_path, checkpoint, weights, depth, graph1_gflops):
    """The GPU script's logic, on the CPU (eager only: compiling takes minutes here)."""
    pytest.importorskip("torch")
    out = tmp_path / "gpu.json"
    extra = ["--checkpoint", str(ROOT / checkpoint)] if checkpoint else []
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_torch.py"), "--configs", "edge",
                        "--dtypes", "fp32,bf16", "--modes", "eager", "--device", "cpu", "--frames", "3",
                        "--warmup", "1", "--json", str(out), *extra], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    assert [(row["config"], row["dtype"], row["mode"]) for row in rep["rows"]] == [("edge", "fp32", "eager"),
                                                                                  ("edge", "bf16", "eager")]
    assert all(row["fps"] > 0 and row["p50_ms"] <= row["p99_ms"] and row["graph2_p50_ms"] > 0 for row in rep["rows"])
    edge = rep["configs"]["edge"]
    assert graph1_gflops[0] < edge["graph1_gflops"] < graph1_gflops[1] and edge["graph2_gflops"] > 0
    assert edge["weights"].endswith(weights) and edge["depth"] == depth


def test_gpu_torch_benchmark_rejects_unknown_dtype(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_torch.py"), "--dtypes", "fp8",
                        "--device", "cpu", "--json", str(tmp_path / "x.json")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "unknown dtypes ['fp8']" in r.stderr
    assert not (tmp_path / "x.json").exists()


def test_ntc_ablation_sweep_only_stops_after_the_sweeps(micro_export, tmp_path):
    rep, _ = _ntc_ablation(micro_export, tmp_path, 10, 1_000_320, "--lost-searches", "1:1:0,1.5:2:1", "--sweep-only")
    assert set(rep["lost_search_sweep"]) == {"1:1:0", "1.5:2:1"}
    assert not {"updates_on", "updates_off", "paper_band"} & set(rep)


@pytest.mark.parametrize("guard_scores, chosen", [
    # hold-still 50: the 1.5:3:3 arm has the best mean but falls 2 below it on the guard set -> next best
    ({"1:1:0": 50.0, "1.5:3:3": 48.0, "1.5:3:10": 49.5}, "1.5:3:10"),
    # every arm within 1 -> the best mean
    ({"1:1:0": 50.0, "1.5:3:3": 49.5, "1.5:3:10": 49.5}, "1.5:3:3"),
    # only holding still is within 1
    ({"1:1:0": 50.0, "1.5:3:3": 45.0, "1.5:3:10": 48.9}, "1:1:0"),
])
def test_choose_lost_search_keeps_the_guard_set_within_tolerance(guard_scores, chosen):
    choose = _load_script("choose_lost_search", "selection").choose_lost_search
    other = {"1:1:0": 40.0, "1.5:3:3": 50.0, "1.5:3:10": 45.0}
    assert choose({"devr5": guard_scores, "dark0": other}, "devr5", 1.0) == chosen


@pytest.mark.parametrize("guard_scores, incumbent, margin, chosen", [
    # means: 1:1:0 45, 1.5:3:3 50, 1.5:3:10 47.25 (with the other set's scores below)
    ({"1:1:0": 50.0, "1.5:3:3": 50.0, "1.5:3:10": 49.5}, "1.5:3:10", 3.0, "1.5:3:10"),  # best mean +2.75: kept
    ({"1:1:0": 50.0, "1.5:3:3": 50.0, "1.5:3:10": 49.5}, "1.5:3:10", 2.5, "1.5:3:3"),   # beaten by more than 2.5
    ({"1:1:0": 50.0, "1.5:3:3": 50.0, "1.5:3:10": 49.5}, "1.5:3:10", 0.0, "1.5:3:3"),   # margin 0: the plain best mean
    ({"1:1:0": 50.0, "1.5:3:3": 50.0, "1.5:3:10": 48.0}, "1.5:3:10", 9.0, "1.5:3:3"),   # incumbent outside the guard: not kept
    ({"1:1:0": 50.0, "1.5:3:3": 45.0, "1.5:3:10": 49.5}, "1:1:0", 3.0, "1:1:0"),        # 1.5:3:10 +2.25 over it: kept
])
def test_choose_lost_search_keeps_the_incumbent_unless_beaten_by_the_margin(guard_scores, incumbent, margin, chosen):
    choose = _load_script("choose_lost_search", "selection").choose_lost_search
    other = {"1:1:0": 40.0, "1.5:3:3": 50.0, "1.5:3:10": 45.0}
    sweeps = {"devr5": guard_scores, "dark0": other}
    assert choose(sweeps, "devr5", 1.0, incumbent=incumbent, margin=margin) == chosen


def test_choose_lost_search_refuses_mismatched_sets():
    choose = _load_script("choose_lost_search", "selection").choose_lost_search
    with pytest.raises(ValueError, match="different arms"):
        choose({"a": {"1:1:0": 1.0}, "b": {"1:1:0": 1.0, "2:2:2": 1.0}}, "a", 1.0)
    with pytest.raises(ValueError, match="baseline arm 1:1:0"):
        choose({"a": {"2:2:2": 1.0}}, "a", 1.0)
    with pytest.raises(ValueError, match="incumbent arm 2:2:2"):
        choose({"a": {"1:1:0": 1.0}}, "a", 1.0, incumbent="2:2:2")
    with pytest.raises(ValueError, match="margin must be >= 0"):
        choose({"a": {"1:1:0": 1.0}}, "a", 1.0, incumbent="1:1:0", margin=-1.0)


@pytest.mark.parametrize("guard, chosen", [
    ({"0.0": 47.0, "0.1": 49.5, "0.3": 50.0}, "0.1"),   # 0.0 has the best mean but is 3 below 0.3 on the guard
    ({"0.0": 49.2, "0.1": 49.5, "0.3": 50.0}, "0.0"),   # all within 1 of the baseline: the best mean
    ({"0.0": 45.0, "0.1": 48.0, "0.3": 50.0}, "0.3"),   # only the baseline is within 1
])
def test_choose_lost_threshold_from_the_threshold_sweeps(tmp_path, guard, chosen, capsys):
    script = _load_script("choose_lost_search", "selection")
    synth = {"0.0": 45.0, "0.1": 41.0, "0.3": 40.0}
    reports = []
    for name, sweep in (("devr5", guard), ("synthval", synth)):
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({"lost_threshold_sweep": sweep, "lost_threshold": 0.3}))
        reports.append(f"{name}={path}")
    assert script.main([*reports, "--sweep", "lost_threshold", "--baseline", "0.3"]) == 0
    assert capsys.readouterr().out.strip() == chosen
    # the stored 0.3 kept unless beaten on the mean by more than the margin (a margin of 10 keeps it
    # wherever the guard admits it: it is the baseline)
    assert script.main([*reports, "--sweep", "lost_threshold", "--baseline", "0.3", "--incumbent", "0.3",
                        "--margin", "10"]) == 0
    assert capsys.readouterr().out.strip() == "0.3"
    with pytest.raises(SystemExit):  # a threshold choice needs the baseline it is bounded by
        script.main([*reports, "--sweep", "lost_threshold"])
    with pytest.raises(SystemExit):  # the search sweep is absent from these reports
        script.main(reports)


def _ship_reports(cand: dict, fp32: dict, shipped: dict, peer: dict, se: float = 0.01, head: dict | None = None,
                  gates: dict | None = None, pc: dict | None = None):
    """Per-set report JSONs as ``matrack-rt report --against MATrack-shipped-int8 --json`` writes them:
    AUC in [0, 1] per set for the candidate int8 (its paired gap to the shipped file = the AUC difference,
    standard error ``se``), its fp32, the shipped int8 and NanoTrack."""
    def row(auc, paired=None):
        return {"auc": auc, **({"paired": paired} if paired else {})}

    def gap(a, s):
        return {"against": "MATrack-shipped-int8", "mean": a - s, "sem": se}

    reports = {}
    for s in cand:
        reports[s] = {"MATrack-c-int8": row(cand[s], gap(cand[s], shipped[s])), "MATrack-c": row(fp32[s]),
                      "MATrack-shipped-int8": row(shipped[s]), "NanoTrackV2": row(peer[s], gap(peer[s], shipped[s]))}
        if head:
            reports[s]["MATrack-c-int8head"] = row(head[s], gap(head[s], shipped[s]))
        if gates:
            reports[s]["MATrack-c-int8gates"] = row(gates[s], gap(gates[s], shipped[s]))
        if pc:
            reports[s]["MATrack-c-int8pc"] = row(pc[s], gap(pc[s], shipped[s]))
    return reports


SETS = ("dev", "dev_r5", "dark_s0", "dark_s1", "dark_s2", "synth")
_BASE = dict(zip(SETS, (0.58, 0.50, 0.48, 0.41, 0.44, 0.52)))
_PEER = dict(zip(SETS, (0.56, 0.53, 0.44, 0.37, 0.44, 0.47)))


@pytest.mark.parametrize("cand, peer, ships, failing", [
    ({**_BASE}, _PEER, True, set()),                                      # equal everywhere: no worse
    ({**_BASE, "dev": 0.565}, _PEER, True, set()),                        # 1.5 below on dev/, within 2 SE (2.0)
    ({**_BASE, "dev": 0.545}, _PEER, False, {"i_floors", "ii_no_set_worse_beyond_noise", "iii_together_no_worse"}),
    # below NanoTrack on the first darkened seed alone, above it on the mean: the floor reads the mean
    ({**_BASE, "dark_s0": 0.43}, _PEER, False, {"ii_no_set_worse_beyond_noise"}),  # together -0.42: holds
    ({**_BASE}, {**_PEER, "dark_s0": 0.50, "dark_s1": 0.45}, False, {"i_floors"}),  # darkened mean 44.3 < 46.3
    ({**_BASE, "dev": 0.57, "dev_r5": 0.49, "synth": 0.51}, _PEER, False, {"iii_together_no_worse"}),  # -0.75
])
def test_ship_check_rules(cand, peer, ships, failing):
    judge = _load_script("ship_check", "selection").judge
    out = judge(_ship_reports(cand, cand, _BASE, peer), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["ships_on_accuracy"] is ships
    assert {r for r, ok in out["rules"].items() if not ok} == failing


def test_ship_check_picks_the_recipe_within_the_drift_bound():
    judge = _load_script("ship_check", "selection").judge
    fp32 = {**_BASE, "dev": 0.60}
    out = judge(_ship_reports(_BASE, fp32, _BASE, _PEER, head=fp32), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8head"  # dynamic drifts -2.0 on dev/, the head recipe 0
    out = judge(_ship_reports(_BASE, fp32, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8" and out["rules"]["iv_drift_within_bound"] is False
    # all three within the bound: the AKTG-in-fp32 recipe first; only it outside: the dynamic one
    out = judge(_ship_reports(fp32, fp32, _BASE, _PEER, head=fp32, gates=fp32), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8gates"
    out = judge(_ship_reports(fp32, fp32, _BASE, _PEER, gates=_BASE), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8"
    # the per-channel recipe comes third: taken when the first two drift, passed over when one holds
    out = judge(_ship_reports(_BASE, fp32, _BASE, _PEER, gates=_BASE, pc=fp32, head=fp32), "MATrack-c",
                ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8pc" and out["rules"]["iv_drift_within_bound"] is True
    out = judge(_ship_reports(fp32, fp32, _BASE, _PEER, gates=_BASE, pc=fp32), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"])
    assert out["recipe"] == "MATrack-c-int8"


@pytest.mark.parametrize("drift_sets, recipe, within", [
    (("dev", "synth"), "MATrack-c-int8", False),            # one pass: the int8 file drifts -2.0 on dev/
    (("dev_r5", "synth"), "MATrack-c-int8", True),          # with restarts it is within the bound
    (("dev", "dev_r5", "synth"), "MATrack-c-int8", False),  # every named set counts
])
def test_ship_check_reads_the_drift_on_the_named_sets(drift_sets, recipe, within):
    judge = _load_script("ship_check", "selection").judge
    fp32 = {**_BASE, "dev": 0.60, "dev_r5": 0.505}
    out = judge(_ship_reports(_BASE, fp32, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
                drift_sets=drift_sets)
    assert out["recipe"] == recipe and sorted(out["drift"]) == sorted(drift_sets)
    assert out["rules"]["iv_drift_within_bound"] is within


@pytest.mark.parametrize("only_set", ["dev_r20", "heldout"])
@pytest.mark.parametrize("r20_int8, within", [(0.51, True), (0.525, False), (0.495, False)])
def test_ship_check_reads_a_drift_only_set_for_rule_iv_alone(r20_int8, within, only_set):
    """dev_r20 holds only the candidate's own rows, paired against its fp32 file; heldout (candidate.sh's
    HELDOUT) is paired against another file than the shipped one here: either moves rule (iv) and nothing else
    (no shipped or NanoTrack rows are needed, and the paired check against the shipped file skips it)."""
    judge = _load_script("ship_check", "selection").judge
    fp32 = {**_BASE, "dev_r5": 0.53}  # the 5-restart read drifts -3.0
    reports = _ship_reports(_BASE, fp32, _BASE, _PEER)
    reports[only_set] = {"MATrack-c": {"auc": 0.51},
                         "MATrack-c-int8": {"auc": r20_int8, "paired": {"against": "MATrack-c", "mean": 0.0, "sem": 0.0}}}
    out = judge(reports, "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"], drift_sets=(only_set, "synth"))
    assert out["drift"][only_set] == pytest.approx(r20_int8 - 0.51)
    assert out["rules"]["iv_drift_within_bound"] is within and only_set not in out["paired"]
    assert out["ships_on_accuracy"] is within
    with_r5 = judge(reports, "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"], drift_sets=("dev_r5", "synth"))
    assert with_r5["rules"]["iv_drift_within_bound"] is False


@pytest.mark.parametrize("drift_sets", [(), ("dev_r9",), ("dev", "night")])
def test_ship_check_refuses_unknown_drift_sets(drift_sets):
    judge = _load_script("ship_check", "selection").judge
    with pytest.raises(ValueError, match="drift sets"):
        judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
              drift_sets=drift_sets)


def test_ship_check_refuses_reports_paired_against_another_file():
    judge = _load_script("ship_check", "selection").judge
    reports = _ship_reports(_BASE, _BASE, _BASE, _PEER)
    with pytest.raises(ValueError, match="--against MATrack-d3n9a-int8gates"):
        judge(reports, "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"], shipped="MATrack-d3n9a-int8gates")
    assert judge(reports, "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"], shipped="MATrack-shipped-int8")["recipe"]


def test_ntc_ablation_single_threshold_is_set_not_swept(micro_export, tmp_path):
    rep, _ = _ntc_ablation(micro_export, tmp_path, 10, 1_000_330, "--lost-thresholds", "0.3",
                           "--lost-searches", "1:1:0", "--sweep-only")
    assert rep["lost_threshold"] == 0.3 and "lost_threshold_sweep" not in rep
    assert set(rep["lost_search_sweep"]) == {"1:1:0"}


def test_fps_default_row_is_the_calibrated_engine(micro_export, tmp_path):
    pytest.importorskip("openvino")
    import os
    import shutil

    from matrack_rt import OnnxModel
    from matrack_rt.calibration import calibration_path
    from matrack_rt.graph_io import ntc_path_for

    _, g1 = micro_export
    model = tmp_path / "m.onnx"
    shutil.copy(g1, model)
    shutil.copy(ntc_path_for(str(g1)), ntc_path_for(str(model)))
    calibration_path(model).write_text(json.dumps({
        "model_id": OnnxModel(model).metadata.model_id, "cpu_count": os.cpu_count(), "intra_op_threads": 1,
        "spin": True, "engine": "openvino-f32", "engine_threads": 1, "engine_model": "m.onnx"}))
    out = tmp_path / "fps.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), "--model", str(model), "--frames", "8",
                        "--warmup", "2", "--rounds", "2", "--threads", "default,1", "--no-torch", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(out.read_text())
    default = rep["summary"]["tracker_default"]
    assert default["variant"] == "calib" and default["model"] == "m.onnx"
    row = next(x for x in rep["results"] if x["variant"] == "calib")
    assert row["provider"] == "openvino-f32" and row["engine"] == "openvino f32, 1 thread" and row["fps"] > 0


@pytest.mark.parametrize("reference, engine, drift, restarts", [
    ({"dev": 59.1, "synthetic": 51.9}, {"dev": 58.2, "synthetic": 50.9}, {"dev": -0.9, "synthetic": -1.0}, 1),
    ({"dev": 50.0, "synthetic": 50.0}, {"dev": 51.004, "synthetic": 49.996}, {"dev": 1.0, "synthetic": -0.0}, 5),
])
def test_engine_drift_record(reference, engine, drift, restarts):
    from matrack_rt.calibration import engine_check_failure

    rec = _load_script("engine_drift").drift_record("id1", reference, {"openvino-bf16": engine}, "cmd", restarts)
    assert rec["model_id"] == "id1" and rec["bound"] == 1.0 and rec["command"] == "cmd"
    assert rec["restarts"] == restarts
    got = rec["engines"]["openvino-bf16"]
    assert {s: v["drift"] for s, v in got.items()} == pytest.approx(drift)
    assert got["dev"]["reference_auc"] == round(reference["dev"], 2)
    assert engine_check_failure("openvino-bf16", got) is None  # what calibrate reads back


@pytest.mark.parametrize("argv, message", [
    (["--engines", "openvino-f32", "--restarts", "0"], "--restarts must be >= 1"),
    (["--engines", "onnxruntime"], "--engines"),
])
def test_engine_drift_refuses_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit):
        _load_script("engine_drift").main(argv)
    assert message in capsys.readouterr().err


def test_tables_prints_each_rows_interval_against_the_peer(tmp_path):
    row = {"provider": "CPUExecutionProvider", "fps": 200.0, "p50_ms": 5.0, "p90_ms": 6.0, "p99_ms": 7.0,
           "graph1_ms": 4.0, "ntc_ms": 0.1, "crop_ms": 0.02, "decode_ms": 0.01, "outside_sessions_fraction": 0.1}
    peer_rounds = [150.0, 250.0, 180.0, 220.0, 160.0, 240.0]
    rep = {
        "machine": {"cpu": "test", "cores": 2, "onnxruntime": "x"}, "source": "clip", "frames": 60, "warmup": 5,
        "results": [
            row | {"variant": "int8", "precision": "int8-dynamic", "threads": 1, "round_fps": [1.3 * f for f in peer_rounds]},
            row | {"variant": "fp32", "precision": "fp32", "threads": 1, "round_fps": [0.7 * f for f in peer_rounds]},
        ],
        "peer": {"name": "NanoTrack", "fps": 200.0, "p50_ms": 5.0, "p90_ms": 6.0, "p99_ms": 7.0, "round_fps": peer_rounds},
    }
    path = tmp_path / "fps.json"
    path.write_text(json.dumps(rep))
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "tables.py"), str(path)],
                         capture_output=True, text=True, check=True).stdout
    lines = {ln.split(" |")[0].strip("| "): ln for ln in out.splitlines() if "threads 1 spin" in ln}
    assert "1.30x" in lines["int8 int8-dynamic threads 1 spin True"] and "faster" in lines["int8 int8-dynamic threads 1 spin True"]
    assert "0.70x" in lines["fp32 fp32 threads 1 spin True"] and "slower" in lines["fp32 fp32 threads 1 spin True"]


def _noise_sequence(root: Path, frames: int, hidden: range, seed: int) -> Path:
    """A one-sequence UAVDark135-layout set of random frames, the target at (40, 30, 20, 16) except on
    the ``hidden`` frames (NaN boxes, as matrack-rt synth writes them)."""
    import cv2

    rng = np.random.default_rng(seed)
    (root / "data_seq" / "s1").mkdir(parents=True)
    (root / "anno").mkdir()
    for i in range(frames):
        cv2.imwrite(str(root / "data_seq" / "s1" / f"{i + 1:05d}.jpg"), rng.integers(0, 255, (96, 128, 3), np.uint8))
    rows = ["NaN,NaN,NaN,NaN" if i in hidden else "40,30,20,16" for i in range(frames)]
    (root / "anno" / "s1.txt").write_text("\n".join(rows) + "\n")
    return root


def test_hidden_targets_counts_what_the_tracker_says_while_the_target_is_out(micro_export, tmp_path):
    _, g1 = micro_export
    root = _noise_sequence(tmp_path / "set", 10, range(3, 7), seed=7)
    out = _load_script("hidden_targets", "selection").diagnose(str(g1), str(root))
    assert list(out) == ["s1"]
    r = out["s1"]
    assert r["hidden_frames"] == 4 and 0 <= r["ok_while_hidden"] <= 4
    assert r["frames_to_recover"] is None or 0 <= r["frames_to_recover"] <= 2


@pytest.mark.parametrize("widen", [1.0, 2.0, 3.0])
def test_search_region_widens_the_trackers_region(micro_export, widen):
    from matrack_rt.session import OnnxModel
    from matrack_rt.tracker import search_region

    m = OnnxModel(micro_export[1], intra_op_threads=1).metadata
    box = np.array([40.0, 30.0, 20.0, 16.0])
    base, wide = search_region(box, m), search_region(box, m, widen)
    assert wide.scale == pytest.approx(base.scale / widen, rel=0.02)  # ceil() of the side: within a px
    centre = lambda info: info.to_frame(np.array([0, 0, m.search_size, m.search_size]))[:2] + m.search_size / info.scale / 2  # noqa: E731
    np.testing.assert_allclose(centre(wide), [50.0, 38.0], atol=1e-6)


@pytest.mark.parametrize("env, message", [
    ({"RECIPES": "int8 int8gates int8fast"}, "unknown recipe 'int8fast' in RECIPES"),  # refused before any file is read
    ({"RECIPES": "int8 int8pc"}, "data/dev_night is missing"),                         # known recipes: on to the data check
    ({"LOST_SEARCHES": "1.5:3:10,1.5:3:3"}, "must include the hold-still arm 1:1:0"),
    ({"LOST_SEARCHES": "1.5:3:10,1:1:0"}, "data/dev_night is missing"),
    ({"LOST_SEARCHES": "1:1:0:0.3:10"}, "must include the hold-still arm 1:1:0"),      # an arm that begins 1:1:0 is not it
    ({"INCUMBENT_SEARCH": "1.5:3:9"}, "INCUMBENT_SEARCH 1.5:3:9 must be one of LOST_SEARCHES"),
    ({"INCUMBENT_SEARCH": "1.5:3:10"}, "data/dev_night is missing"),                   # one of the default arms
    ({"INCUMBENT_SEARCH": "1.5:3:1", "LOST_SEARCHES": "1:1:0,1.5:3:10"}, "must be one of LOST_SEARCHES"),  # not a prefix match
])
def test_candidate_script_checks_its_arguments_first(tmp_path, env, message):
    run = subprocess.run(["bash", str(ROOT / "selection" / "candidate.sh"), "ckpt.pt", "x"], cwd=tmp_path,
                         env={"PATH": "/usr/bin:/bin", **env}, capture_output=True, text=True)
    assert run.returncode == 2 and message in run.stderr
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize("flags, isa", [
    ("fpu avx2 fma", ["avx2"]),                                                   # an AVX2 EPYC
    ("avx2 avx512f avx512_vnni avx512_bf16 amx_bf16 amx_int8", ["avx2", "avx512f", "avx512_vnni", "avx512_bf16",
                                                                "amx_int8", "amx_bf16"]),  # the AMX Xeon
    (None, []),                                                                   # no /proc/cpuinfo
])
def test_fps_machine_record_names_the_isa_flags_speed_depends_on(monkeypatch, flags, isa):
    fps = _fps_module()
    monkeypatch.setattr(fps, "cpuinfo_field", lambda name: {"flags": flags, "model name": "CPU X"}.get(name))
    rec = fps.machine()
    assert rec["isa"] == isa and rec["cpu"] == "CPU X"


def _vanish_row(test_scene, passed=None, followed=30, fails_at=None):
    """A probe row: the test scene, then 40 scenes (seeds 0-39) of which the first ``followed`` were followed;
    of those, ``passed`` pass (the failed ones at the front), or every one but the seeds ``fails_at`` names.
    The summary is counted from the trials, as vanish_probe.py counts it."""
    fails = set(range(followed - passed)) if fails_at is None else set(fails_at)
    trials = [{"seed": -1, "followed": True, "passed": test_scene}]
    trials += [{"seed": i, "followed": i < followed, "passed": i < followed and i not in fails} for i in range(40)]
    n_passed = sum(t["passed"] for t in trials[1:])
    return {"test_scene_passed": test_scene, "trials": trials,
            "more_scenes": {"passed": n_passed, "followed": followed, "pass_rate": n_passed / followed, "trials": 40}}


@pytest.mark.parametrize("cand, holds", [
    (_vanish_row(True, 24), True),              # the shipped file's rate (24 of 30)
    (_vanish_row(True, 28, followed=34), True),  # more scenes followed, a higher rate
    (_vanish_row(True, 23), False),             # one scene fewer
    (_vanish_row(True, 25, followed=32), False),  # more passes but a lower rate (78% < 80%)
    (_vanish_row(False, 30), False),            # the CI's scene fails
])
def test_ship_check_rule_v_reads_the_vanish_probe(cand, holds):
    judge = _load_script("ship_check", "selection").judge
    vanish = {"MATrack-c-int8": cand, "MATrack-shipped-int8": _vanish_row(True, 24)}
    out = judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
                vanish=vanish, vanish_rule="rate")
    assert out["rules"]["v_says_lost"] is holds and out["ships_on_accuracy"] is holds
    assert "v_says_lost" not in judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c",
                                      ["dark_s0", "dark_s1", "dark_s2"])["rules"]  # no probe: rules (i)-(iv)
    with pytest.raises(ValueError, match=r"rows \['MATrack-c-int8'\] missing"):
        judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
              vanish={"MATrack-shipped-int8": _vanish_row(True, 24)})


# the shipped row fails seeds 0-5 of the 30 it followed (24 pass); the candidate's rows fail the seeds named
@pytest.mark.parametrize("cand, losses, wins, holds", [
    (_vanish_row(True, 24), 0, 0, True),                               # the same scenes fail
    (_vanish_row(True, fails_at=range(10)), 4, 0, True),               # 4 lost: 4 <= 2 * sqrt(4)
    (_vanish_row(True, fails_at=range(11)), 5, 0, False),              # 5 lost: 5 > 2 * sqrt(5)
    (_vanish_row(True, fails_at=range(20, 28)), 8, 6, True),           # 8 lost, 6 won: net 2 <= 7.5
    (_vanish_row(True, fails_at=range(6, 10)), 4, 6, True),            # more won than lost
    (_vanish_row(False, fails_at=[]), 0, 6, False),                    # the CI's scene fails
    (_vanish_row(True, followed=20, fails_at=range(14, 20)), 6, 6, True),  # scenes 20-29 not followed: unpaired
])
def test_ship_check_rule_v_paired_form_is_a_sign_test_over_seeds(cand, losses, wins, holds):
    module = _load_script("ship_check", "selection")
    vanish = {"MATrack-c-int8": cand, "MATrack-shipped-int8": _vanish_row(True, 24)}
    out = module.judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
                       vanish=vanish)  # paired is the default form
    v = out["vanish"]
    assert (v["losses"], v["wins"]) == (losses, wins)
    assert out["rules"]["v_says_lost"] is holds and out["ships_on_accuracy"] is holds


def test_ship_check_refuses_an_unknown_vanish_rule():
    judge = _load_script("ship_check", "selection").judge
    with pytest.raises(ValueError, match=r"vanish rule 'ratio': expected one of \['paired', 'rate'\]"):
        judge(_ship_reports(_BASE, _BASE, _BASE, _PEER), "MATrack-c", ["dark_s0", "dark_s1", "dark_s2"],
              vanish_rule="ratio")


def test_vanish_probe_writes_named_rows_and_exits_on_the_test_scene(micro_export, tmp_path):
    _, g1 = micro_export
    script = _load_script("vanish_probe", "selection")
    out = tmp_path / "vanish.json"
    rc = script.main([str(g1), "--scenes", "1", "--names", "MATrack-m", "--json", str(out)])
    (row,) = json.loads(out.read_text())["rows"]
    assert row["name"] == "MATrack-m" and len(row["trials"]) == 2 and row["more_scenes"]["trials"] == 1
    assert rc == (0 if row["test_scene_passed"] else 1)
    assert row["trials"][0]["seed"] == script.TEST_SCENE
    with pytest.raises(SystemExit):
        script.main([str(g1), "--names", "a,b"])  # two names for one model


def test_ort_modes_benchmark_times_every_setting(micro_export, tmp_path):
    _, g1 = micro_export
    out = tmp_path / "modes.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ort_modes.py"), str(g1), "--rounds", "2",
                        "--runs", "2", "--settle-ms", "0", "--json", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["settings"]
    assert set(rows) >= {"sequential_1", "sequential_2", "parallel_1x2"}
    assert rows["sequential_1"]["speed_vs_sequential_1"]["median"] == 1.0
    assert all(row["median_ms"] > 0 for row in rows.values())
    assert rows["parallel_2x2"]["parallel"] and not rows["sequential_2_block4"]["parallel"]
    # the runtime's rewrites (SkipLayerNormFusion off) against every rewrite, per thread count
    assert rows["sequential_1"]["disabled_optimizers"] == ["SkipLayerNormFusion"]
    assert rows["sequential_1_every_rewrite"]["disabled_optimizers"] == []
    pairs = json.loads(out.read_text())["pairs"]
    assert set(pairs) == {"rewrites_off_vs_on_1", "rewrites_off_vs_on_2"}
    assert all(p["median"] > 0 for p in pairs.values())


@pytest.mark.parametrize("args, message", [
    (["missing.onnx"], "not found"),
    (["MODEL", "--rounds", "0"], "must be >= 1"),
])
def test_ort_modes_benchmark_rejects_bad_arguments(micro_export, args, message):
    _, g1 = micro_export
    args = [str(g1) if a == "MODEL" else a for a in args]
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "ort_modes.py"), *args], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr


@pytest.mark.parametrize("args, message", [
    (["--configs", "base,huge"], "unknown configuration 'huge'"),
    (["--configs", "edge", "--config-rounds", "0"], "--config-rounds and --config-frames must be at least 1"),
    (["--configs", "edge", "--config-frames", "0"], "--config-rounds and --config-frames must be at least 1"),
])
def test_fps_benchmark_checks_the_configuration_table_arguments_first(args, message):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), *args], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr


@pytest.mark.parametrize("durations, best", [([1.0, 0.5, 1.5], 0.5), ([2.0], 2.0), ([0.4, 0.4], 0.4)])
def test_fps_matmul_peak_is_the_best_trial(monkeypatch, durations, best):
    fps = _fps_module()
    stamps = iter([t for d in durations for t in (0.0, d)])  # each trial: start, end

    class FakeTime:
        perf_counter = staticmethod(lambda: next(stamps))

    monkeypatch.setattr(fps, "time", FakeTime)
    got = fps.matmul_peak_gflops(1, size=32, reps=2, trials=len(durations))
    assert got == pytest.approx(2 * 32 ** 3 * 2 / best / 1e9)


def test_fps_configuration_rows_time_both_engines_in_turns():
    pytest.importorskip("torch")
    fps = _fps_module()
    (row,) = fps.bench_configs(["edge"], threads=1, frames=3, rounds=3, settle_s=0.0)
    assert row["config"] == "edge" and row["frames"] == 3 and row["tokens"] == 163
    assert len(row["ort_round_fps"]) == len(row["torch_round_fps"]) == 3
    ratio = row["ort_vs_torch_by_round"]
    assert ratio["rounds"] == 3 and ratio["min"] <= ratio["median"] <= ratio["max"]
    assert row["matmul_peak_gflops"] == max(row["matmul_peak_readings"]) > 0
    assert row["ort_fraction_of_peak"] == pytest.approx(row["gflops"] * row["ort_fps"] / row["matmul_peak_gflops"])


def test_fps_targets_table_times_the_multitracker_against_separate_trackers(micro_export, micro_batch_export, tmp_path):
    out = tmp_path / "fps.json"
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), "--model", str(micro_export[1]),
                        "--batch-model", str(micro_batch_export[1]), "--frames", "8", "--warmup", "2", "--threads",
                        "1", "--no-torch", "--rounds", "4", "--targets", "1,3", "--targets-frames", "8",
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["targets"]
    assert [row["targets"] for row in rows] == [1, 3]
    for row in rows:
        assert len(row["round_fps"]["multi"]) == len(row["round_fps"]["separate"]) == 4  # taking turns, 4 rounds
        assert "default" not in row["round_fps"]  # Tracker() loads the shipped model, not --model: not compared
        assert row["multi_targets_per_s"] == pytest.approx(row["targets"] * 1000 / row["multi_frame_ms"])
        assert row["multi_vs_separate_by_round"]["rounds"] == 4


@pytest.mark.parametrize("args, message", [
    (["--targets", "0,2"], "--targets counts must be >= 1"),
    (["--targets", "two"], "--targets must be comma-separated counts"),
    (["--targets", "2", "--targets-frames", "2", "--rounds", "5"], "at least --rounds"),
])
def test_fps_refuses_bad_target_counts(args, message):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fps.py"), *args], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and message in r.stderr
