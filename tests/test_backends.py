"""OpenVINO and OpenCV DNN run the same two graphs as onnxruntime: outputs within 1e-3 on fresh
random crops, and the same boxes over a 100-frame sequence."""

import json
import os
import re
import shutil

import numpy as np
import pytest

from matrack_rt import ModelFileError, ModelMismatchError, OnnxModel, Tracker
from matrack_rt.backends import OpenCVDnnBackend, OpenVINOBackend, engine_label
from matrack_rt.loader import load_model, make_backend
from matrack_rt.errors import ConfigError
from matrack_rt.eval.metrics import overlap_ratio
from matrack_rt.graph_io import GRAPH1_OUTPUTS, ntc_path_for
from matrack_rt.session import encode_templates
from matrack_rt.synth import SceneConfig, make_sequence


def openvino_available():
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


BACKENDS = [pytest.param(OpenCVDnnBackend, id="opencv"),
            pytest.param(OpenVINOBackend, id="openvino",
                         marks=pytest.mark.skipif(not openvino_available(), reason="openvino not installed"))]


@pytest.mark.parametrize("make", BACKENDS)
@pytest.mark.parametrize("fixture", ["micro_export", "edge_export", "micro_self_export", "shipped_fp32"])
def test_graph_parity_with_onnxruntime(make, fixture, request):
    _, g1 = request.getfixturevalue(fixture)
    ref, other = OnnxModel(g1, intra_op_threads=1), make(g1)
    assert other.metadata.model_id == ref.metadata.model_id
    m = ref.metadata
    for _ in range(3):
        rng = np.random.default_rng()
        zs, zd = (rng.integers(0, 256, (1, m.template_size, m.template_size, 3), dtype=np.uint8) for _ in range(2))
        x = rng.integers(0, 256, (1, m.search_size, m.search_size, 3), dtype=np.uint8)
        ta, tb = encode_templates(ref, zs, zd), encode_templates(other, zs, zd)
        assert np.abs(ta - tb).max() / max(1.0, np.abs(ta).max()) <= 1e-3
        a, b = ref.run_graph1(ta, x), other.run_graph1(ta, x)
        for name in GRAPH1_OUTPUTS:
            err = np.abs(a[name] - b[name]).max() / max(1.0, np.abs(a[name]).max())
            assert err <= 1e-3, (name, err)
        (ca, _), (cb, _) = (m_.run_ntc(a["search_tokens"], a["dynamic_tokens"], zs, zd) for m_ in (ref, other))
        assert abs(ca - cb) <= 1e-3


@pytest.mark.parametrize("make", BACKENDS)
@pytest.mark.parametrize("fixture, lost_threshold, atol_px", [
    # random weights, never declared lost: every frame follows the argmax, so the boxes must agree tightly
    ("edge_export", 0.0, 0.05),
    # the shipped pair with its own settings: its sharp peaks move a box by up to ~0.4 px for a 1e-3
    # change of the score map, fed back through 100 crops (measured); with the lost threshold
    # at 0 it would follow a flat map's argmax after the target leaves, which no two engines pick alike
    ("shipped_fp32", None, 1.0),
])
def test_same_boxes_over_100_frames(make, fixture, lost_threshold, atol_px, request):
    _, g1 = request.getfixturevalue(fixture)
    seq = make_sequence(1_000_077, 101, SceneConfig(width=320, height=240, backgrounds="procedural"))
    runs = []
    for backend in (OnnxModel(g1, intra_op_threads=1), make(g1)):
        t = Tracker(backend, lost_threshold=lost_threshold)
        t.init(seq.frames[0], seq.boxes[0])
        runs.append([t.track(f) for f in seq.frames[1:]])
    a = np.array([r.box for r in runs[0]])
    b = np.array([r.box for r in runs[1]])
    np.testing.assert_allclose(a, b, atol=atol_px)  # px, over 100 frames of feedback
    assert overlap_ratio(a, b).min() >= 0.95
    for key in ("template_updated", "ok"):  # the same decisions on every frame
        assert [getattr(r, key) for r in runs[0]] == [getattr(r, key) for r in runs[1]], key


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed")
def test_openvino_precision_is_explicit(micro_export):
    _, g1 = micro_export
    with pytest.raises(ConfigError, match="explicit"):
        OpenVINOBackend(g1, precision="auto")
    assert OpenVINOBackend(g1).precision == "f32"


@pytest.mark.parametrize("kind", ["opencv"] + (["openvino"] if openvino_available() else []))
def test_backends_check_the_pair(kind, micro_export, edge_export, tmp_path):
    _, g1 = micro_export
    _, e1 = edge_export
    with pytest.raises(ModelMismatchError, match="do not belong together"):
        make_backend(kind, g1, ntc_path=str(e1).replace(".onnx", ".ntc.onnx"))
    with pytest.raises(ModelFileError, match="not found"):
        make_backend(kind, tmp_path / "missing.onnx")
    with pytest.raises(ConfigError, match="unknown backend"):
        make_backend("tensorrt", g1)


def _openvino_runs_bf16() -> bool:
    import openvino as ov

    return "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")


@pytest.mark.parametrize("engine, cls, precision", [
    ("onnxruntime", OnnxModel, None),
    ("opencv", OpenCVDnnBackend, "f32"),
    pytest.param("openvino-f32", OpenVINOBackend, "f32",
                 marks=pytest.mark.skipif(not openvino_available(), reason="openvino not installed")),
    pytest.param("openvino-bf16", OpenVINOBackend, "bf16",
                 marks=pytest.mark.skipif(not openvino_available(), reason="openvino not installed")),
])
def test_engine_model_builds_the_named_engine(engine, cls, precision, micro_export):
    from matrack_rt.loader import load_model

    _, g1 = micro_export
    if precision == "bf16" and not _openvino_runs_bf16():
        # OpenVINO would compile f32 for the bf16 hint here (no AMX / AVX512-BF16): refused, not mislabelled
        with pytest.raises(ConfigError, match="as f32, not bf16, on this CPU.*use openvino-f32"):
            load_model(engine, g1, threads=1)
        return
    model = load_model(engine, g1, threads=1)
    assert isinstance(model, cls)
    assert getattr(model, "precision", None) == precision
    assert Tracker(model).model is model


def test_engine_model_refuses_an_unknown_engine(micro_export):
    from matrack_rt.loader import ENGINES, load_model

    with pytest.raises(ConfigError, match="unknown engine 'openvino'") as exc:
        load_model("openvino", micro_export[1])  # the precision must be named
    assert all(e in str(exc.value) for e in ENGINES)


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed")
def test_eval_engine_openvino_f32_writes_the_boxes_onnxruntime_writes(micro_export, tmp_path, capsys):
    from matrack_rt.cli import main
    from matrack_rt.eval.datasets import read_boxes
    from matrack_rt.synth import write_dataset

    _, g1 = micro_export
    root, results = tmp_path / "night", tmp_path / "results"
    names = write_dataset(root, 2, 10, cfg=SceneConfig(width=160, height=120, backgrounds="procedural"))
    for engine in ("onnxruntime", "openvino-f32"):
        assert main(["eval", "--dataset", "synthetic", "--root", str(root), "--model", str(g1), "--name", engine,
                     "--engine", engine, "--results", str(results), "--quiet"]) == 0
    for n in names:
        a, b = (read_boxes(results / "synthetic" / e / f"{n}.txt") for e in ("onnxruntime", "openvino-f32"))
        np.testing.assert_allclose(a, b, atol=0.05)


@pytest.mark.parametrize("kind, engine, message", [
    ("nano", "openvino-f32", "matrack tracker only"),
    ("matrack", "tensorrt", "unknown engine"),
])
def test_tracker_spec_checks_the_engine(kind, engine, message):
    from matrack_rt.eval.trackers import TrackerSpec

    with pytest.raises(ConfigError, match=message):
        TrackerSpec(kind, "somewhere", engine=engine)


# --- engines chosen by calibration (matrack-rt calibrate --engines) ----------------------------------

OK_CHECK = {"dev": {"drift": -0.9}, "synthetic": {"drift": 1.0}}


@pytest.mark.parametrize("check, reason", [
    (OK_CHECK, None),  # the bound is inclusive
    ({"dev": {"drift": 0.0}, "synthetic": {"drift": 0.0}, "extra": {"drift": 9.0}}, None),  # only CHECK_SETS count
    (None, "no AUC drift check for openvino-bf16"),
    ({"dev": {"drift": 0.5}}, "no synthetic drift"),
    ({"dev": {"drift": "0.1"}, "synthetic": {"drift": 0.0}}, "no dev drift"),
    ({"dev": {"drift": True}, "synthetic": {"drift": 0.0}}, "no dev drift"),
    ({"dev": 0.3, "synthetic": {"drift": 0.0}}, "no dev drift"),
    ({"dev": {"drift": 1.01}, "synthetic": {"drift": 0.0}}, r"drifts \+1.01 AUC points on dev"),
    ({"dev": {"drift": 0.2}, "synthetic": {"drift": -1.5}}, r"drifts -1.50 AUC points on synthetic"),
])
def test_engine_check_failure(check, reason):
    from matrack_rt.calibration import engine_check_failure

    got = engine_check_failure("openvino-bf16", check)
    if reason is None:
        assert got is None
    else:
        assert got is not None and re.search(reason, got), got


@pytest.mark.parametrize("name, fp32", [
    ("m.onnx", "m.onnx"), ("m.int8.onnx", "m.onnx"), ("m.int8s.onnx", "m.onnx"), ("m.int8h.onnx", "m.onnx"),
    ("m.fp16.onnx", "m.onnx"), ("m.int8.x.onnx", "m.int8.x.onnx"),
])
def test_fp32_graph_of_and_checks_path(name, fp32, tmp_path):
    from matrack_rt.calibration import engine_checks_path
    from matrack_rt.graph_io import fp32_graph_of

    assert fp32_graph_of(tmp_path / name) == tmp_path / fp32
    assert engine_checks_path(tmp_path / name) == tmp_path / (fp32[: -len(".onnx")] + ".engines.json")


def _pair_copy(micro_export, tmp_path, name="m.onnx"):
    _, g1 = micro_export
    model = tmp_path / name
    shutil.copy(g1, model)
    shutil.copy(ntc_path_for(str(g1)), ntc_path_for(str(model)))
    return model, OnnxModel(model).metadata.model_id


def test_engine_checks_are_read_only_for_their_model(micro_export, tmp_path):
    from matrack_rt.calibration import engine_checks_path, read_engine_checks

    model, model_id = _pair_copy(micro_export, tmp_path)
    path = engine_checks_path(model)
    assert read_engine_checks(model, model_id) == {}  # no file
    path.write_text(json.dumps({"model_id": model_id, "engines": {"openvino-f32": OK_CHECK}}))
    assert read_engine_checks(model, model_id) == {"openvino-f32": OK_CHECK}
    assert read_engine_checks(model, "another-model") == {}
    path.write_text("{ not json")
    assert read_engine_checks(model, model_id) == {}


def test_calibrate_refuses_an_engine_without_a_passing_check(micro_export, tmp_path):
    from matrack_rt.calibrate import calibrate
    from matrack_rt.calibration import calibration_path, engine_checks_path
    from matrack_rt.cli import main

    model, model_id = _pair_copy(micro_export, tmp_path)
    with pytest.raises(ConfigError, match=r"openvino-bf16 may not compete .* no AUC drift check"):
        calibrate(model, frames=5, engines=["openvino-bf16"])
    engine_checks_path(model).write_text(json.dumps(
        {"model_id": model_id, "engines": {"openvino-bf16": {"dev": {"drift": -2.0}, "synthetic": {"drift": 0.0}}}}))
    with pytest.raises(ConfigError, match=r"drifts -2.00 AUC points on dev"):
        calibrate(model, frames=5, engines=["openvino-bf16"])
    with pytest.raises(ConfigError, match="unknown engine"):
        calibrate(model, frames=5, engines=["openvino"])
    assert not calibration_path(model).exists()  # refused before anything was measured or written
    assert main(["calibrate", str(model), "--frames", "5", "--engines", "openvino-bf16"]) == 2


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed")
def test_calibrate_lets_a_checked_engine_compete(micro_export, tmp_path):
    from matrack_rt.calibrate import calibrate
    from matrack_rt.calibration import engine_checks_path

    model, model_id = _pair_copy(micro_export, tmp_path, "m.int8.onnx")  # the engine runs the fp32 name
    _pair_copy(micro_export, tmp_path, "m.onnx")
    engine_checks_path(model).write_text(json.dumps({"model_id": model_id, "engines": {"openvino-f32": OK_CHECK}}))
    rec = calibrate(model, frames=5, engines=["openvino-f32"])
    n = min(os.cpu_count() or 1, 4)
    assert [k for k in rec["fps"] if k.startswith("openvino-f32@")] == [f"openvino-f32@{t}" for t in range(1, n + 1)]
    ort_best = max(v for k, v in rec["fps"].items() if "@" not in k)
    ov_best = max(v for k, v in rec["fps"].items() if "@" in k)
    if rec["engine"] == "openvino-f32":
        assert rec["engine_model"] == "m.onnx" and rec["engine_threads"] in range(1, n + 1) and ov_best >= ort_best
    else:
        assert rec["engine"] == "onnxruntime" and ov_best <= ort_best


@pytest.mark.skipif(not openvino_available(), reason="openvino not installed")
def test_engine_model_runs_the_calibrated_engine_or_falls_back(micro_export, tmp_path, monkeypatch):
    import matrack_rt.loader as loader
    from matrack_rt.calibration import calibration_path

    model, model_id = _pair_copy(micro_export, tmp_path, "m.int8.onnx")
    _pair_copy(micro_export, tmp_path, "m.onnx")
    record = {"model_id": model_id, "cpu_count": os.cpu_count(), "intra_op_threads": 1, "spin": True,
              "engine": "openvino-f32", "engine_threads": 2, "engine_model": "m.onnx"}
    calibration_path(model).write_text(json.dumps(record))
    be = load_model(None, model)
    assert isinstance(be, OpenVINOBackend) and (be.precision, be.threads, be.path.name) == ("f32", 2, "m.onnx")
    assert engine_label(be) == "openvino f32, 2 threads"
    assert isinstance(load_model("onnxruntime", model), OnnxModel)  # a named engine wins
    assert load_model(None, model, threads=1).threads == 1  # so does a thread count
    for broken in ({"engine": "openvino-fp64"}, {"engine_threads": 0}, {"engine_model": "../m.onnx"},
                   {"model_id": "another-model"}):
        calibration_path(model).write_text(json.dumps({**record, **broken}))
        assert isinstance(load_model(None, model), OnnxModel), broken
    calibration_path(model).write_text(json.dumps(record))

    def no_openvino(*a, **k):
        raise ModelFileError("the OpenVINO backend needs openvino")

    monkeypatch.setattr(loader, "OpenVINOBackend", no_openvino)
    with pytest.warns(RuntimeWarning, match="chose openvino-f32, which cannot run here"):
        be = load_model(None, model)
    assert isinstance(be, OnnxModel) and engine_label(be).startswith("onnxruntime ")
