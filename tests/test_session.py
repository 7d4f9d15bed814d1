import shutil
import os
from pathlib import Path

import numpy as np
import pytest

from matrack_rt import LostSearch, MATrackError, ModelFileError, ModelMismatchError, OnnxModel, Tracker
from matrack_rt.graph_io import ntc_path_for
from matrack_rt.session import default_providers, encode_templates

onnx = pytest.importorskip("onnx")


def _set_meta(src, dst, **changes):
    proto = onnx.load(str(src))
    for p in proto.metadata_props:
        if p.key in changes:
            p.value = changes[p.key]
    onnx.save(proto, str(dst))


def test_default_providers_end_with_cpu():
    provs = default_providers()
    assert provs[-1] == "CPUExecutionProvider" and "AzureExecutionProvider" not in provs


def test_missing_model_file(tmp_path):
    with pytest.raises(ModelFileError, match="not found") as info:
        Tracker(tmp_path / "nope.onnx")
    assert isinstance(info.value, OSError)


def test_missing_ntc_graph(micro_export, tmp_path):
    _, g1 = micro_export
    shutil.copy(g1, tmp_path / "alone.onnx")
    with pytest.raises(ModelFileError, match="NTC graph not found"):
        OnnxModel(tmp_path / "alone.onnx")


@pytest.mark.parametrize("content", [b"", b"\x00\x01garbage" * 100, b"<html>not a model</html>"])
def test_corrupt_model_file(tmp_path, content):
    path = tmp_path / "bad.onnx"
    path.write_bytes(content)
    shutil.copy(path, tmp_path / "bad.ntc.onnx")
    with pytest.raises(ModelFileError, match="cannot load"):
        OnnxModel(path)


def test_onnx_file_that_is_not_a_matrack_graph(tmp_path):
    from onnx import TensorProto, helper

    node = helper.make_node("Identity", ["a"], ["b"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("a", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("b", TensorProto.FLOAT, [1])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, str(tmp_path / "other.onnx"))
    onnx.save(model, str(tmp_path / "other.ntc.onnx"))
    with pytest.raises(ModelFileError, match="not a matrack-rt graph"):
        OnnxModel(tmp_path / "other.onnx")


def test_pair_with_different_model_ids(micro_export, tmp_path):
    _, g1 = micro_export
    shutil.copy(g1, tmp_path / "m.onnx")
    _set_meta(ntc_path_for(str(g1)), tmp_path / "m.ntc.onnx", **{"matrack_rt.model_id": "0123456789abcdef"})
    with pytest.raises(ModelMismatchError, match="do not belong together"):
        OnnxModel(tmp_path / "m.onnx")


def test_format_1_graphs_are_refused_with_the_fix(micro_export, tmp_path):
    """Format 1 (graph 1 took the three crops) cannot run on this runtime: the error says so."""
    _, g1 = micro_export
    _set_meta(g1, tmp_path / "m.onnx", **{"matrack_rt.format": "1"})
    shutil.copy(ntc_path_for(str(g1)), tmp_path / "m.ntc.onnx")
    with pytest.raises(ModelFileError, match=r"format '1', this runtime reads '2' \(re-export"):
        OnnxModel(tmp_path / "m.onnx")


def test_swapped_roles(micro_export, tmp_path):
    _, g1 = micro_export
    with pytest.raises(ModelMismatchError, match="roles"):
        OnnxModel(ntc_path_for(str(g1)), g1)


def test_inputs_that_contradict_metadata(micro_export, tmp_path):
    _, g1 = micro_export
    _set_meta(g1, tmp_path / "m.onnx", **{"matrack_rt.search_size": "128", "matrack_rt.feat_size": "8"})
    shutil.copy(ntc_path_for(str(g1)), tmp_path / "m.ntc.onnx")
    with pytest.raises(ModelMismatchError, match="metadata implies"):
        OnnxModel(tmp_path / "m.onnx")


def test_explicit_ntc_path_and_unknown_provider(micro_export, tmp_path):
    _, g1 = micro_export
    shutil.copy(ntc_path_for(str(g1)), tmp_path / "elsewhere.onnx")
    m = OnnxModel(g1, tmp_path / "elsewhere.onnx", providers=["CPUExecutionProvider"])
    assert m.active_providers == ["CPUExecutionProvider"]
    with pytest.raises(MATrackError, match="not available"):
        OnnxModel(g1, providers=["NoSuchExecutionProvider"])


def test_model_argument_of_wrong_type():
    with pytest.raises(ModelFileError, match="path"):
        Tracker(12345)


@pytest.mark.parametrize("fixture", ["micro_export", "micro_self_export"])
def test_sessions_run_on_random_inputs(fixture, request, rng):
    _, g1 = request.getfixturevalue(fixture)
    m = OnnxModel(g1)
    t = (rng.random((1, 32, 32, 3)) * 255).astype(np.uint8)
    tokens = encode_templates(m, t, t)
    assert tokens.shape == m.metadata.token_shapes["template_tokens"] and tokens.dtype == np.float32
    out = m.run_graph1(tokens, (rng.random((1, 64, 64, 3)) * 255).astype(np.uint8))
    assert out["score_map"].shape == (1, 1, 4, 4)
    t2 = (rng.random((1, 32, 32, 3)) * 255).astype(np.uint8)
    conf, tokens2 = m.run_ntc(out["search_tokens"], out["dynamic_tokens"], t, t2)
    assert 0 < conf < 1 and tokens2.shape == tokens.shape
    np.testing.assert_array_equal(encode_templates(m, t, t2), tokens2)  # the same encoding either way
    assert np.abs(tokens2 - tokens).max() > 1e-4  # and it depends on the dynamic crop


def _fake_sysfs(root, topology):
    """cpuN/topology/{physical_package_id,core_id} for each (package, core) of ``topology``, or no files at all
    for None."""
    for cpu, pc in enumerate(topology):
        d = root / f"cpu{cpu}" / "topology"
        d.mkdir(parents=True)
        if pc is not None:
            (d / "physical_package_id").write_text(f"{pc[0]}\n")
            (d / "core_id").write_text(f"{pc[1]}\n")
    return root


@pytest.mark.parametrize("topology, expected", [
    ([(0, 0), (0, 1)], 2),                     # two cores, no SMT
    ([(0, 0), (0, 0), (0, 1), (0, 1)], 2),     # two cores with two hyperthreads each
    ([(0, 0), (1, 0)], 2),                     # the same core id on two sockets
    ([(0, 0), None], 0),                       # unreadable topology: leave it to onnxruntime
])
def test_usable_physical_cores(tmp_path, monkeypatch, topology, expected):
    from matrack_rt.session import usable_physical_cores

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(len(topology))), raising=False)
    assert usable_physical_cores(_fake_sysfs(tmp_path, topology)) == expected


def test_usable_physical_cores_follows_the_affinity_mask(tmp_path, monkeypatch):
    from matrack_rt.session import usable_physical_cores

    sysfs = _fake_sysfs(tmp_path, [(0, 0), (0, 1), (0, 2), (0, 3)])
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {1, 3}, raising=False)  # e.g. taskset -c 1,3
    assert usable_physical_cores(sysfs) == 2
    monkeypatch.delattr(os, "sched_getaffinity", raising=False)  # macOS, Windows
    assert usable_physical_cores(sysfs) == 0


@pytest.mark.parametrize("props, expected", [
    ({"matrack_rt.intra_op_threads": "2", "matrack_rt.gflops": "0.9"}, 2),  # the model's own choice wins
    ({"matrack_rt.intra_op_threads": "1"}, 1),
    ({"matrack_rt.gflops": "0.94"}, 3),                                      # else the physical cores
    ({"matrack_rt.intra_op_threads": "many", "matrack_rt.gflops": "0.9"}, 3),  # malformed: ignored
])
def test_default_intra_op_threads(tmp_path, monkeypatch, props, expected):
    from matrack_rt.session import default_intra_op_threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2}, raising=False)
    assert default_intra_op_threads(props, _fake_sysfs(tmp_path, [(0, 0), (0, 1), (0, 2)])) == expected


def test_auto_threads_and_spin_options(micro_export):
    from matrack_rt import OnnxModel
    from matrack_rt.session import usable_physical_cores

    _, g1 = micro_export
    assert OnnxModel(g1).intra_op_threads == usable_physical_cores()  # no recommendation, no calibration
    assert OnnxModel(g1, intra_op_threads=2, spin=False).intra_op_threads == 2
    with pytest.raises(ValueError, match="spin"):
        OnnxModel(g1, spin="no")


def test_calibration_is_written_and_used_only_for_its_model_and_machine(micro_export, tmp_path, monkeypatch):
    import json
    import os

    from matrack_rt import OnnxModel, Tracker
    from matrack_rt.calibrate import calibrate
    from matrack_rt.calibration import calibration_path
    from matrack_rt.cli import main
    from matrack_rt.loader import onnx_model
    from matrack_rt.session import usable_physical_cores

    _, g1 = micro_export
    model = tmp_path / "m.onnx"
    shutil.copy(g1, model)
    shutil.copy(ntc_path_for(str(g1)), ntc_path_for(str(model)))
    rec = calibrate(model, frames=12)
    path = calibration_path(model)
    assert path.name == "m.threads.json" and json.loads(path.read_text())["model_id"] == rec["model_id"]
    n = min(os.cpu_count() or 1, 4)
    assert len(rec["fps"]) == 2 * n and rec["intra_op_threads"] in range(1, n + 1)
    om = onnx_model(model)  # the loader applies the calibration; OnnxModel alone takes what it is given
    assert om.calibrated and (om.intra_op_threads, om.spin) == (rec["intra_op_threads"], rec["spin"])
    assert Tracker(model).model.calibrated  # a Tracker built from a path goes through the loader
    assert not OnnxModel(model).calibrated and OnnxModel(model).intra_op_threads == usable_physical_cores()
    assert onnx_model(model, intra_op_threads=0).calibrated is False  # an explicit choice wins
    for change in ({"model_id": "someone-else"}, {"cpu_count": 999}, {"intra_op_threads": "two"}):
        path.write_text(json.dumps({**rec, **change}))
        assert not onnx_model(model).calibrated
    path.write_text("{ not json")
    assert not onnx_model(model).calibrated and onnx_model(model).intra_op_threads == usable_physical_cores()
    assert main(["calibrate", str(model), "--frames", "5", "--out", str(tmp_path / "no" / "dir.json")]) == 2


GROWTH, MAX, DELAY = (f"matrack_rt.lost_search_{k}" for k in ("growth", "max_scale", "delay"))


@pytest.mark.parametrize("extra, expected", [
    ({}, None),
    ({GROWTH: "1.5", MAX: "3.0", DELAY: "3"}, LostSearch(1.5, 3.0, 3)),
    (LostSearch(1.25, 2.0, 0).to_props(), LostSearch(1.25, 2.0, 0)),  # what export writes, read back
    (LostSearch(1.5, 3.0, 10, 0.3).to_props(), LostSearch(1.5, 3.0, 10, 0.3)),
    (LostSearch(1.5, 3.0, 10, 0.3, 20).to_props(), LostSearch(1.5, 3.0, 10, 0.3, 20)),
    (LostSearch(1.5, 3.0, 10, 0.3, 0, 5).to_props(), LostSearch(1.5, 3.0, 10, 0.3, 0, 5)),
    ({GROWTH: "1.5", MAX: "3.0", DELAY: "3", "matrack_rt.lost_search_coast": "-1"}, "coast must be"),
    ({GROWTH: "1.5", MAX: "3.0", DELAY: "3", "matrack_rt.lost_search_scan": "-2"}, "scan must be"),
    ({GROWTH: "1.5", MAX: "3.0", DELAY: "3", "matrack_rt.lost_search_reacquire": "1.5"}, "reacquire must be"),
    ({GROWTH: "1.5", DELAY: "3"}, "lost_search_max_scale is missing"),
    ({MAX: "3", DELAY: "3"}, "lost_search_growth is missing"),
    ({GROWTH: "0.5", MAX: "3", DELAY: "0"}, "growth must be"),
    ({GROWTH: "fast", MAX: "3", DELAY: "0"}, "malformed"),
    ({GROWTH: "1.5", MAX: "3", DELAY: "1.5"}, "malformed"),
])
def test_lost_search_metadata(micro_export, extra, expected):
    check_metadata_field(micro_export, extra, "lost_search", expected)


def check_metadata_field(micro_export, extra: dict, field: str, expected) -> None:
    """The micro graph's metadata with ``extra`` keys read back: ``field`` equals ``expected``, or, when
    ``expected`` is a string, reading it fails with a message matching it."""
    from matrack_rt.session import ModelMetadata

    _, g1 = micro_export
    props = {p.key: p.value for p in onnx.load(str(g1)).metadata_props} | extra
    if isinstance(expected, str):
        with pytest.raises(ModelFileError, match=expected):
            ModelMetadata.from_props(props, "g1.onnx")
    else:
        assert getattr(ModelMetadata.from_props(props, "g1.onnx"), field) == expected


WINDOW, LEAD = "matrack_rt.window_power", "matrack_rt.motion_lead"


@pytest.mark.parametrize("extra, field, expected", [
    ({}, "window_power", 1.0),  # files exported before the key: OSTrack's window
    ({WINDOW: "0.5"}, "window_power", 0.5),
    ({WINDOW: "0.0"}, "window_power", 0.0),
    ({WINDOW: "-1"}, "window_power", "window_power must be a finite number >= 0"),
    ({WINDOW: "nan"}, "window_power", "window_power must be"),
    ({WINDOW: "soft"}, "window_power", "malformed"),
    ({}, "motion_lead", 0.0),  # files exported before the key: the region on the last box
    ({LEAD: "0.5"}, "motion_lead", 0.5),
    ({LEAD: "2.5"}, "motion_lead", r"motion_lead must be a finite number in \[0, 2\]"),
    ({LEAD: "-1"}, "motion_lead", "motion_lead must be"),
    ({LEAD: "fast"}, "motion_lead", "malformed"),
])
def test_runtime_setting_metadata(micro_export, extra, field, expected):
    check_metadata_field(micro_export, extra, field, expected)


@pytest.mark.parametrize("text, name, expected", [
    ("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2\n\nprocessor\t: 1\nmodel name\t: other\n",
     "model name", "AMD EPYC"),                                     # the first CPU's line
    ("processor\t: 0\nflags\t\t: fpu avx2\n", "flags", "fpu avx2"),
    ("processor\t: 0\nFeatures\t: fp asimd\n", "flags", None),    # ARM names its flags otherwise
])
def test_cpuinfo_field_reads_the_first_cpus_line(tmp_path, text, name, expected):
    from matrack_rt.session import cpuinfo_field

    path = tmp_path / "cpuinfo"
    path.write_text(text)
    assert cpuinfo_field(name, path) == expected
    assert cpuinfo_field(name, tmp_path / "missing") is None


@pytest.mark.parametrize("providers, expected", [
    (["CPUExecutionProvider"], ("SkipLayerNormFusion",)),                       # the CPU runs the graph
    (["CUDAExecutionProvider", "CPUExecutionProvider"], ()),                   # a GPU keeps its fused kernel
    (["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"], ()),
    (["OpenVINOExecutionProvider", "CPUExecutionProvider"], ()),
])
def test_disabled_optimizers_follow_the_providers(providers, expected):
    from matrack_rt.session import disabled_optimizers_for

    assert disabled_optimizers_for(providers) == expected


def _optimized_ops(path, tmp_path, disabled):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.optimized_model_filepath = str(tmp_path / f"opt_{len(disabled)}.onnx")
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"], disabled_optimizers=list(disabled))
    return sess, {n.op_type for n in onnx.load(so.optimized_model_filepath).graph.node}


def test_the_disabled_rewrite_exists_and_changes_no_output(micro_export, tmp_path, rng):
    """onnxruntime ignores an unknown optimizer name silently: the graph must fuse with every rewrite on,
    not with the runtime's list, and the runtime's session gives the fused session's outputs."""
    from matrack_rt.session import CPU_DISABLED_OPTIMIZERS

    _, g1 = micro_export
    fused, ops_fused = _optimized_ops(g1, tmp_path, ())
    _, ops_runtime = _optimized_ops(g1, tmp_path, CPU_DISABLED_OPTIMIZERS)
    assert "SkipLayerNormalization" in ops_fused
    assert "SkipLayerNormalization" not in ops_runtime
    m = OnnxModel(g1, providers=["CPUExecutionProvider"])
    t = (rng.random((1, 32, 32, 3)) * 255).astype(np.uint8)
    feeds = {"template_tokens": encode_templates(m, t, t), "search": (rng.random((1, 64, 64, 3)) * 255).astype(np.uint8)}
    ours = m.run_graph1(**feeds)
    for name, ref in zip([o.name for o in fused.get_outputs()], fused.run(None, feeds)):
        np.testing.assert_allclose(ours[name], ref, rtol=1e-4, atol=1e-5)


def test_the_runtime_sessions_turn_the_rewrites_off(micro_export, monkeypatch):
    import onnxruntime as ort

    from matrack_rt import session as session_module

    seen = []
    real = ort.InferenceSession

    def recording(path, opts=None, providers=None, **kwargs):
        seen.append((Path(path).name, tuple(kwargs.get("disabled_optimizers") or ())))
        return real(path, opts, providers=providers, **kwargs)

    monkeypatch.setattr(session_module.ort, "InferenceSession", recording)
    _, g1 = micro_export
    OnnxModel(g1, providers=["CPUExecutionProvider"], intra_op_threads=1)
    assert {name for name, _ in seen} == {g1.name, Path(ntc_path_for(str(g1))).name}  # both graphs
    assert all(disabled == session_module.CPU_DISABLED_OPTIMIZERS for _, disabled in seen)
