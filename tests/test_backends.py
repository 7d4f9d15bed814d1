"""OpenVINO and OpenCV DNN run the same two graphs as onnxruntime: outputs within 1e-3 on fresh
random crops, and the same boxes over a 100-frame sequence."""

import numpy as np
import pytest

from matrack_rt import ModelFileError, ModelMismatchError, OnnxModel, Tracker
from matrack_rt.backends import OpenCVDnnBackend, OpenVINOBackend, make_backend
from matrack_rt.errors import ConfigError
from matrack_rt.graph_io import GRAPH1_OUTPUTS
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
@pytest.mark.parametrize("fixture", ["micro_export", "edge_export"])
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
def test_same_boxes_over_100_frames(make, edge_export):
    _, g1 = edge_export
    seq = make_sequence(1_000_077, 101, SceneConfig(width=320, height=240, backgrounds="procedural"))
    runs = []
    for backend in (OnnxModel(g1, intra_op_threads=1), make(g1)):
        t = Tracker(backend, lost_threshold=0.0)
        t.init(seq.frames[0], seq.boxes[0])
        runs.append([t.track(f) for f in seq.frames[1:]])
    a = np.array([r.box for r in runs[0]])
    b = np.array([r.box for r in runs[1]])
    np.testing.assert_allclose(a, b, atol=0.05)  # px, over 100 frames of feedback
    assert [r.template_updated for r in runs[0]] == [r.template_updated for r in runs[1]]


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


@pytest.mark.parametrize("engine, cls, precision", [
    ("onnxruntime", OnnxModel, None),
    ("opencv", OpenCVDnnBackend, "f32"),
    pytest.param("openvino-f32", OpenVINOBackend, "f32",
                 marks=pytest.mark.skipif(not openvino_available(), reason="openvino not installed")),
    pytest.param("openvino-bf16", OpenVINOBackend, "bf16",
                 marks=pytest.mark.skipif(not openvino_available(), reason="openvino not installed")),
])
def test_engine_model_builds_the_named_engine(engine, cls, precision, micro_export):
    from matrack_rt.backends import engine_model

    _, g1 = micro_export
    model = engine_model(engine, g1, threads=1)
    assert isinstance(model, cls)
    assert getattr(model, "precision", None) == precision
    assert Tracker(model).model is model


def test_engine_model_refuses_an_unknown_engine(micro_export):
    from matrack_rt.backends import ENGINES, engine_model

    with pytest.raises(ConfigError, match="unknown engine 'openvino'") as exc:
        engine_model("openvino", micro_export[1])  # the precision must be named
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
