import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from matrack_rt.cli import main
from matrack_rt.errors import MATrackError
from matrack_rt.eval.datasets import load_dataset
from matrack_rt.eval.metrics import ope_scores, target_size_px
from matrack_rt.synth import SceneConfig, make_sequence, write_dataset

SMALL = SceneConfig(width=160, height=120, backgrounds="procedural")


@pytest.fixture
def clip_folder(tmp_path):
    seq = make_sequence(1_000_100, 12, SMALL)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(seq.frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), f)
    return folder, seq


def test_track_image_folder_writes_one_box_per_frame_and_a_video(clip_folder, micro_export, tmp_path, capsys):
    folder, seq = clip_folder
    _, g1 = micro_export
    box = ",".join(f"{v:.1f}" for v in seq.boxes[0])
    rc = main(["track", str(folder), "--box", box, "--model", str(g1), "--out", str(tmp_path / "b.txt"),
               "--video", str(tmp_path / "v.mp4"), "--quiet"])
    assert rc == 0
    lines = (tmp_path / "b.txt").read_text().splitlines()
    assert len(lines) == 12 and all(len(line.split(",")) == 4 for line in lines)
    cap = cv2.VideoCapture(str(tmp_path / "v.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    assert "tracked 11 of 12 frames" in capsys.readouterr().out


def test_track_video_file(clip_folder, micro_export, tmp_path):
    folder, seq = clip_folder
    _, g1 = micro_export
    video = tmp_path / "in.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, (160, 120))
    for f in seq.frames:
        w.write(f)
    w.release()
    assert main(["track", str(video), "--box", "10,10,20,20", "--model", str(g1), "--out", str(tmp_path / "b.txt"), "--quiet"]) == 0
    assert len((tmp_path / "b.txt").read_text().splitlines()) == 12


def test_track_several_boxes_writes_mot_rows_and_a_video_with_ids(clip_folder, micro_batch_export, tmp_path, capsys):
    folder, seq = clip_folder
    boxes = [",".join(f"{v:.1f}" for v in seq.boxes[0]), "10,10,20,16", "100,70,24,20"]
    args = ["track", str(folder), "--model", str(micro_batch_export[1]), "--out", str(tmp_path / "t.csv"),
            "--video", str(tmp_path / "v.mp4"), "--quiet"]
    assert main(args[:2] + [a for b in boxes for a in ("--box", b)] + args[2:]) == 0
    lines = (tmp_path / "t.csv").read_text().splitlines()
    assert lines[0] == "frame,id,x,y,w,h,score,ok" and len(lines) == 1 + 12 * 3  # a row per target and frame
    rows = [line.split(",") for line in lines[1:]]
    assert [(int(r[0]), int(r[1])) for r in rows] == [(f, i) for f in range(1, 13) for i in (1, 2, 3)]
    first = {int(r[1]): [float(v) for v in r[2:6]] for r in rows[:3]}
    np.testing.assert_allclose(first[2], [10, 10, 20, 16])  # the init frame writes the boxes as given
    assert all(r[7] in ("0", "1") for r in rows) and all(0 <= float(r[6]) <= 1 for r in rows)
    assert int(cv2.VideoCapture(str(tmp_path / "v.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    printed = capsys.readouterr().out
    assert "tracked 11 of 12 frames" in printed and "3 targets" in printed


@pytest.mark.parametrize("args, message", [
    (["--box", "1,2,3,4", "--box", "5,6,7,8", "--mavlink", "udpout:127.0.0.1:14550"], "tracks one target"),
    (["--box", "1,2,3,4", "--box", "5,6,7,8", "--model", "{fixed}"], "batch axis"),
    (["--box", "1,2,3,4", "--box", "500,6,7,8", "--model", "{batched}"], "outside"),
])
def test_several_boxes_refuse_what_cannot_work(clip_folder, micro_export, micro_batch_export, tmp_path, args, message,
                                               capsys):
    folder, _ = clip_folder
    out = tmp_path / "t.csv"
    args = [a.replace("{fixed}", str(micro_export[1])).replace("{batched}", str(micro_batch_export[1])) for a in args]
    assert main(["track", str(folder), *args, "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["track", "/no/such/source", "--box", "1,2,3,4", "--model", "{model}"], "neither a video"),
        (["track", "{folder}", "--box", "1,2,0,4", "--model", "{model}"], "width and height"),
        (["track", "{folder}", "--box", "1,2,3,4", "--model", "/no/model.onnx"], "not found"),
        (["info", "/no/model.onnx"], "not found"),
    ],
)
def test_cli_errors_are_one_clear_line(args, message, clip_folder, micro_export, capsys):
    folder, _ = clip_folder
    rc = main([a.replace("{folder}", str(folder)).replace("{model}", str(micro_export[1])) for a in args])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_bad_box_syntax_is_rejected_by_argparse(clip_folder):
    folder, _ = clip_folder
    with pytest.raises(SystemExit):
        main(["track", str(folder), "--box", "1,2,3"])


def test_info_prints_metadata(micro_export, capsys):
    _, g1 = micro_export
    assert main(["info", str(g1)]) == 0
    out = capsys.readouterr().out
    assert "matrack_rt.model_id" in out and "matrack_rt.search_size" in out and "template_tokens tensor(float) [1, 10, 32]" in out


def test_eval_writes_results_resumes_and_report_recomputes(micro_export, tmp_path, capsys):
    _, g1 = micro_export
    root, results = tmp_path / "night", tmp_path / "results"
    names = write_dataset(root, 2, 8, cfg=SMALL)
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--model", str(g1), "--name", "ours",
                 "--results", str(results), "--workers", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "P_norm" in out and "ours" in out
    for n in names:
        lines = (results / "synthetic" / "ours" / f"{n}.txt").read_text().splitlines()
        assert len(lines) == 8
        assert len((results / "synthetic" / "ours" / f"{n}_time.txt").read_text().splitlines()) == 8
    # resume: a finished sequence is skipped (its file is left untouched)
    first = results / "synthetic" / "ours" / f"{names[0]}.txt"
    first.write_text("\n".join(["1,1,1,1"] * 8) + "\n")
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--model", str(g1), "--name", "ours",
                 "--results", str(results), "--quiet"]) == 0
    assert first.read_text().startswith("1,1,1,1")
    # the do-nothing baseline through the same runner, then a report of both from files alone
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--tracker", "static",
                 "--results", str(results), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["report", str(results), "--dataset", "synthetic", "--root", str(root), "--json", str(tmp_path / "t.json"),
                 "--per-sequence"]) == 0
    out = capsys.readouterr().out
    assert "ours" in out and "FirstBox" in out and all(n in out for n in names) and "size px" in out
    table = json.loads((tmp_path / "t.json").read_text())
    # per-sequence scores are each sequence's own OPE numbers; the size bins cover every sequence once
    seqs = {s.name: s for s in load_dataset("synthetic", root)}
    for row in table["FirstBox"]["per_sequence"]:
        gt = seqs[row["name"]].ground_truth
        assert row["auc"] == pytest.approx(ope_scores(np.repeat(gt[:1], len(gt), 0), gt)["auc"])
        assert row["target_size_px"] == pytest.approx(target_size_px(gt))
        h, w = cv2.imread(seqs[row["name"]].frames[0]).shape[:2]
        assert row["target_size_percent"] == pytest.approx(100 * target_size_px(gt) / (w * h) ** 0.5)
    for key in ("by_target_size", "by_relative_size"):
        assert sum(b["sequences"] for b in table["ours"][key].values()) == len(names)


def test_opencv_mil_runs_through_the_runner(tmp_path):
    from matrack_rt.eval.runner import run_dataset, score_results
    from matrack_rt.eval.datasets import load_dataset
    from matrack_rt.eval.trackers import TrackerSpec

    root = tmp_path / "night"
    write_dataset(root, 1, 6, cfg=SMALL)
    out = run_dataset(TrackerSpec("mil"), "synthetic", root, tmp_path / "res", progress=False)
    s = score_results(out, load_dataset("synthetic", root))
    assert 0 <= s["auc"] <= 1 and s["fps"] > 0


def test_console_script_entry_point():
    out = subprocess.run([sys.executable, "-m", "matrack_rt.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "demo" in out.stdout and "track" in out.stdout


def test_restarts_score_each_sequence_as_the_mean_of_its_segments(tmp_path, capsys):
    from matrack_rt.eval.datasets import load_dataset, restart_segments
    from matrack_rt.eval.metrics import ope_scores
    from matrack_rt.eval.runner import report, results_folder

    root, results = tmp_path / "night", tmp_path / "results"
    write_dataset(root, 2, 8, cfg=SMALL)
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--tracker", "static",
                 "--results", str(results), "--restarts", "3", "--quiet"]) == 0
    assert "3 restarts per sequence" in capsys.readouterr().out
    seqs = load_dataset("synthetic", root)
    folder = results_folder(results, "synthetic", 3) / "FirstBox"
    expected = []
    for seq in seqs:
        segs = restart_segments(seq, 3)
        assert len(segs) == 3
        aucs = []
        for seg in segs:
            boxes = np.loadtxt(folder / f"{seg.name}.txt", delimiter=",", ndmin=2)
            assert len(boxes) == len(seg)
            np.testing.assert_allclose(boxes, np.tile(seg.ground_truth[0], (len(seg), 1)), atol=1e-3)
            aucs.append(ope_scores(boxes, seg.ground_truth)["auc"])
        expected.append(np.mean(aucs))
    table = report(results, "synthetic", root, restarts=3)
    assert table["FirstBox"]["auc"] == pytest.approx(np.mean(expected))
    # the spread is over sequences (two: |a - b| / 2), not over the six runs
    assert table["FirstBox"]["auc_sem"] == pytest.approx(abs(expected[0] - expected[1]) / 2)
    assert table["FirstBox"]["restarts"] == 3
    # OPE results are kept apart: asking for them when only restart runs exist names the folder
    with pytest.raises(MATrackError, match="restarts=1"):
        report(results, "synthetic", root)


@pytest.mark.parametrize("value", ["0", "-1", "two"])
def test_restarts_must_be_a_positive_integer(value, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["report", str(tmp_path), "--dataset", "otb", "--root", str(tmp_path), "--restarts", value])
    assert "integer >= 1" in capsys.readouterr().err


def test_report_against_pairs_each_sequence(tmp_path, capsys):
    import json

    root, results = tmp_path / "night", tmp_path / "results"
    write_dataset(root, 3, 8, cfg=SMALL)
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--tracker", "static",
                 "--results", str(results), "--quiet"]) == 0
    first, worse = results / "synthetic" / "FirstBox", results / "synthetic" / "Shifted"
    worse.mkdir()
    for f in first.glob("*.txt"):  # the same boxes moved by a few pixels: never better, on every sequence
        if not f.name.endswith("_time.txt"):
            boxes = np.loadtxt(f, delimiter=",", ndmin=2)
            boxes[:, :2] += 3.0
            np.savetxt(worse / f.name, boxes, delimiter=",", fmt="%.3f")
    out = tmp_path / "t.json"
    assert main(["report", str(results), "--dataset", "synthetic", "--root", str(root), "--against", "FirstBox",
                 "--json", str(out)]) == 0
    assert "against FirstBox" in capsys.readouterr().out
    t = json.loads(out.read_text())
    d = t["Shifted"]["paired"]
    per = {s["name"]: s["auc"] for s in t["FirstBox"]["per_sequence"]}
    diffs = [s["auc"] - per[s["name"]] for s in t["Shifted"]["per_sequence"]]
    assert d["against"] == "FirstBox" and d["mean"] == pytest.approx(np.mean(diffs)) and d["mean"] < 0
    assert d["sem"] == pytest.approx(np.std(diffs, ddof=1) / np.sqrt(3))
    assert (d["wins"], d["losses"] + d["ties"], d["sequences"]) == (0, 3, 3)
    assert "paired" not in t["FirstBox"]
    assert main(["report", str(results), "--dataset", "synthetic", "--root", str(root), "--against", "Nobody"]) == 2
    err = capsys.readouterr().err
    assert "Nobody" in err and "FirstBox" in err


def _shifted_copies(results: Path, shifts: dict[str, float]) -> None:
    """Copies of FirstBox's result files with every box moved by ``shift`` px, one tracker folder each."""
    first = results / "synthetic" / "FirstBox"
    for name, shift in shifts.items():
        (results / "synthetic" / name).mkdir()
        for f in first.glob("*.txt"):
            if not f.name.endswith("_time.txt"):
                boxes = np.loadtxt(f, delimiter=",", ndmin=2)
                boxes[:, :2] += shift
                np.savetxt(results / "synthetic" / name / f.name, boxes, delimiter=",", fmt="%.3f")


def test_report_pairs_the_mean_of_replicates_sequence_by_sequence(tmp_path, capsys):
    root, results = tmp_path / "night", tmp_path / "results"
    write_dataset(root, 3, 8, cfg=SMALL)
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--tracker", "static",
                 "--results", str(results), "--quiet"]) == 0
    _shifted_copies(results, {"SeedA": 2.0, "SeedB": 6.0, "Other": 1.0})
    out = tmp_path / "t.json"
    assert main(["report", str(results), "--dataset", "synthetic", "--root", str(root), "--against", "FirstBox",
                 "--replicates", "recipe=SeedA,SeedB", "--json", str(out)]) == 0
    assert "recipe (mean of 2)" in capsys.readouterr().out
    t = json.loads(out.read_text())
    per = {n: {s["name"]: s["auc"] for s in t[n]["per_sequence"]} for n in ("FirstBox", "SeedA", "SeedB")}
    diffs = [(per["SeedA"][k] + per["SeedB"][k]) / 2 - per["FirstBox"][k] for k in per["FirstBox"]]
    d = t["recipe"]["paired"]
    assert t["recipe"]["replicates"] == ["SeedA", "SeedB"] and d["against"] == "FirstBox"
    assert d["mean"] == pytest.approx(np.mean(diffs)) and d["sem"] == pytest.approx(np.std(diffs, ddof=1) / np.sqrt(3))
    # the mean of the runs' paired means, and between the two runs' own reads
    assert d["mean"] == pytest.approx((t["SeedA"]["paired"]["mean"] + t["SeedB"]["paired"]["mean"]) / 2)
    assert t["SeedB"]["paired"]["mean"] < d["mean"] < t["SeedA"]["paired"]["mean"] < 0


@pytest.mark.parametrize("args, message", [
    (["--replicates", "recipe=SeedA,SeedB"], "needs --against"),
    (["--against", "FirstBox", "--replicates", "recipe"], "expected NAME=TRACKER"),
    (["--against", "FirstBox", "--replicates", "recipe=SeedA"], "two or more distinct trackers"),
    (["--against", "FirstBox", "--replicates", "recipe=SeedA,SeedA"], "two or more distinct trackers"),
    (["--against", "FirstBox", "--replicates", "recipe=SeedA,Nobody"], "missing: ['Nobody']"),
    (["--against", "FirstBox", "--replicates", "recipe=SeedA,FirstBox"], "other than 'FirstBox'"),
    (["--against", "FirstBox", "--replicates", "SeedB=SeedA,SeedB"], "is a tracker's of these results"),
    (["--against", "FirstBox", "--replicates", "r=SeedA,SeedB", "--replicates", "r=SeedB,SeedA"], "given twice"),
])
def test_report_refuses_bad_replicates(tmp_path, capsys, args, message):
    root, results = tmp_path / "night", tmp_path / "results"
    write_dataset(root, 2, 6, cfg=SMALL)
    assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--tracker", "static",
                 "--results", str(results), "--quiet"]) == 0
    _shifted_copies(results, {"SeedA": 2.0, "SeedB": 6.0})
    capsys.readouterr()
    assert main(["report", str(results), "--dataset", "synthetic", "--root", str(root), *args]) == 2
    assert message in capsys.readouterr().err
