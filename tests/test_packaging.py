"""What a user's install relies on: the shipped model, the README's commands, the wheel's contents."""

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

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


def test_wheel_carries_the_runtime_and_the_model_files_only(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("matrack_rt-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    models = sorted(n for n in names if n.startswith("matrack_rt/_models/"))
    assert models == [f"matrack_rt/_models/matrack_edge{s}" for s in  # one NTC file for both variants of each export
                      (".engines.json", ".int8.onnx", ".ntc.onnx", ".onnx", "_batch.int8.onnx", "_batch.ntc.onnx")]
    package = [n for n in names if n.startswith("matrack_rt/") and not n.startswith("matrack_rt/_models/")]
    assert package and all(n.endswith((".py", "py.typed")) for n in package), package
    assert not [n for n in names if not n.startswith(("matrack_rt/", "matrack_rt-"))]


def _imports_of(path: Path, module: str, is_package: bool) -> set[str]:
    """Every matrack_rt module ``module`` imports, at the top or inside a function."""
    pkg = module if is_package else module.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                parts = pkg.split(".")
                base = ".".join(parts[: len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found |= {base} | {f"{base}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
    return found


def import_graph(root: Path) -> dict[str, set[str]]:
    """matrack_rt module -> the matrack_rt modules it imports; edges into a package's ``__init__``
    (re-exports) are left out."""
    files = {}
    for f in root.rglob("*.py"):
        parts = f.relative_to(root.parent).with_suffix("").parts
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    packages = {m for m, f in files.items() if f.name == "__init__.py"}
    return {m: {t for t in _imports_of(f, m, m in packages) if t in files and t not in packages and t != m}
            for m, f in files.items() if m not in packages}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles of ``graph``: each a path that comes back to its first module."""
    found, done = [], set()

    def visit(node, path):
        if node in path:
            found.append(path[path.index(node):] + [node])
            return
        if node in done:
            return
        for nxt in sorted(graph.get(node, ())):
            visit(nxt, path + [node])
        done.add(node)

    for node in sorted(graph):
        visit(node, [])
    return found


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
    ({"a": {"b"}, "b": {"a"}}, [["a", "b", "a"]]),
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, [["a", "b", "c", "a"]]),
])
def test_cycles_finds_each_import_cycle(graph, expected):
    assert cycles(graph) == expected


def test_runtime_modules_import_downward_only():
    graph = import_graph(ROOT / "src" / "matrack_rt")
    assert {"matrack_rt.loader", "matrack_rt.session"} <= graph["matrack_rt.tracker"]
    assert cycles(graph) == []
    # the layers of matrack_rt.loader's docstring: session runs onnxruntime only, backends never reach up
    assert not graph["matrack_rt.session"] & {"matrack_rt.calibrate", "matrack_rt.calibration", "matrack_rt.loader",
                                               "matrack_rt.backends", "matrack_rt.tracker"}
    assert not graph["matrack_rt.backends"] & {"matrack_rt.tracker", "matrack_rt.loader", "matrack_rt.calibrate"}


def test_shipped_model_reports_a_lost_target_and_holds_the_box():
    """The target vanishes (leaves the view / is fully covered): ``ok`` turns False within a few
    frames and the box stays put instead of jumping to clutter (``matrack_rt.eval.vanish``)."""
    trial = vanish_trial(Tracker(), TEST_SCENE_SEED)
    assert trial.passed, trial


@pytest.mark.parametrize("batch, stem, shipped", [
    ("1", "matrack_edge", ("matrack_edge.onnx", "matrack_edge.ntc.onnx", "matrack_edge.int8.onnx")),
    ("dynamic", "matrack_edge_batch", ("matrack_edge_batch.ntc.onnx", "matrack_edge_batch.int8.onnx")),
])
def test_the_shipped_files_are_the_export_of_the_committed_checkpoint(tmp_path, batch, stem, shipped):
    """training/build_default.sh's export commands turn checkpoints/matrack_edge.pt into models/ byte for byte,
    so the committed checkpoint is the shipped model and its recipe reproduces the files (the batch-axis export
    too, whose fp32 graph 1 is not shipped)."""
    pytest.importorskip("torch")
    settings = ["--lost-threshold", "0.1", "--lost-search", "1.5,3,10", "--motion-lead", "0.5", "--update-band", "0.3,0.8"]
    script = (ROOT / "training" / "build_default.sh").read_text()
    assert " ".join(settings[:6]) in script and " ".join(settings[6:]) in script  # the same settings as the script
    assert f"--name {stem}" in script
    for cmd in (["export/export_onnx.py", "--checkpoint", str(ROOT / "checkpoints" / "matrack_edge.pt"),
                 "--out", str(tmp_path), "--name", stem, "--batch", batch, *settings],
                ["export/quantize.py", str(tmp_path / f"{stem}.onnx"), "--int8-dynamic"]):
        r = subprocess.run([sys.executable, str(ROOT / cmd[0]), *cmd[1:]], capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
    for name in shipped:
        assert (tmp_path / name).read_bytes() == (ROOT / "models" / name).read_bytes(), name
    assert not (tmp_path / f"{stem}.int8.ntc.onnx").exists()  # the variant shares the fp32 graph's NTC
