"""What a user's install relies on: the shipped model, the README's commands, the wheel's contents."""

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from matrack_rt import Tracker, default_model_path
from matrack_rt.eval.metrics import ope_scores
from matrack_rt.eval.vanish import TEST_SCENE_SEED, vanish_trial
from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, make_sequence

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_model_loads_and_tracks_a_night_clip():
    path = default_model_path()
    assert path.name == "matrack_edge.int8.onnx" and (path.parent / "matrack_edge.onnx").is_file()
    t = Tracker()
    seq = make_sequence(EVAL_SEED_BASE + 42, 60, SceneConfig(backgrounds="procedural"))
    t.init(seq.frames[0], seq.boxes[0])
    boxes = [seq.boxes[0]] + [t.track(f).box for f in seq.frames[1:]]
    s = ope_scores(np.array(boxes), seq.boxes)
    baseline = ope_scores(np.repeat(seq.boxes[:1], len(seq.boxes), 0), seq.boxes)
    assert s["auc"] > baseline["auc"]  # it really follows the target, better than standing still


def test_ci_runs_exactly_the_readme_commands():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    commands = [line for line in ci.splitlines() if line.startswith(("pip ", "python -m pytest"))]
    assert commands, "no set-up or test commands found in .ci/run"
    for cmd in commands:
        assert cmd in readme, f"README does not show the CI command {cmd!r}"


def test_wheel_carries_the_default_model(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("matrack_rt-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "matrack_rt/_models/matrack_edge.onnx" in names
    assert "matrack_rt/_models/matrack_edge.ntc.onnx" in names
    assert "matrack_rt/_models/matrack_edge.int8.onnx" in names
    assert not any(re.search(r"\.pt$", n) for n in names)


def test_shipped_model_reports_a_lost_target_and_holds_the_box():
    """The target vanishes (leaves the view / is fully covered): ``ok`` turns False within a few
    frames and the box stays put instead of jumping to clutter (``matrack_rt.eval.vanish``)."""
    trial = vanish_trial(Tracker(), TEST_SCENE_SEED)
    assert trial.passed, trial
