import numpy as np
import onnx
import onnxruntime as ort
import pytest

torch = pytest.importorskip("torch")

from conftest import MICRO, well_conditioned  # noqa: E402
from matrack_rt.geometry import decode_peak  # noqa: E402
from matrack_rt.graph_io import GRAPH1_OUTPUTS, GRAPH2_OUTPUTS, ntc_path_for  # noqa: E402
from matrack_rt.model import build_model  # noqa: E402
from matrack_rt.model.export import export_graphs  # noqa: E402


def parity(model, g1_path, seeds, tol=1e-4):
    """Both graphs chained as the runtime chains them (graph 2's template tokens into graph 1) vs
    torch's forward; graph 2 also on torch's own tokens, so its own error is measured alone."""
    s1 = ort.InferenceSession(str(g1_path), providers=["CPUExecutionProvider"])
    s2 = ort.InferenceSession(ntc_path_for(str(g1_path)), providers=["CPUExecutionProvider"])
    for seed in seeds:
        inp = model.example_inputs(generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            ref = model(**inp)
        crops = {"template_static": inp["template_static"].numpy(), "template_dynamic": inp["template_dynamic"].numpy()}
        zeros = {"search_tokens": np.zeros(ref["search_tokens"].shape, np.float32),
                 "dynamic_tokens": np.zeros(ref["dynamic_tokens"].shape, np.float32)}
        (tokens,) = s2.run(["template_tokens"], {**zeros, **crops})
        got = dict(zip(GRAPH1_OUTPUTS, s1.run(list(GRAPH1_OUTPUTS), {"template_tokens": tokens,
                                                                     "search": inp["search"].numpy()})))
        got.update(zip(GRAPH2_OUTPUTS, s2.run(list(GRAPH2_OUTPUTS), {
            "search_tokens": got["search_tokens"], "dynamic_tokens": got["dynamic_tokens"], **crops})))
        conf_ref_in, _ = s2.run(list(GRAPH2_OUTPUTS), {"search_tokens": ref["search_tokens"].numpy(),
                                                       "dynamic_tokens": ref["dynamic_tokens"].numpy(), **crops})
        assert set(got) == set(ref)
        for name, r in ref.items():
            r = r.numpy()
            err = np.abs(got[name] - r).max() / max(1.0, float(np.abs(r).max()))
            assert err <= tol, f"{name}: {err:.2e} > {tol} (seed {seed})"
        assert abs(float(conf_ref_in.ravel()[0]) - float(ref["confidence"])) <= tol
        b_ref, _, _ = decode_peak(ref["score_map"][0, 0].numpy(), ref["size_map"][0].numpy(), ref["offset_map"][0].numpy())
        b_ort, _, _ = decode_peak(got["score_map"][0, 0], got["size_map"][0], got["offset_map"][0])
        np.testing.assert_allclose(b_ort, b_ref, atol=1e-4)


def test_micro_parity(micro_export):
    model, g1 = micro_export
    parity(model, g1, seeds=[1, 2, 3])


def test_edge_parity(edge_export):
    model, g1 = edge_export
    parity(model, g1, seeds=[5, 6, 7])


@pytest.mark.parametrize("config", [
    MICRO.replace(template_attention="self"),
    MICRO.replace(template_attention="self", depth=1),
    # the shape a fast edge model takes: two blocks, 112 px search crop
    "edge:search_size=112,depth=2,template_attention=self",
])
def test_self_attention_parity(tmp_path, config):
    """template_attention = "self": graph 2 writes the template stream's cache, graph 1 reads it."""
    if isinstance(config, str):
        name, changes = config.split(":")
        from matrack_rt.config import get_config

        kv = dict(item.split("=") for item in changes.split(","))
        config = get_config(name).replace(**{k: (v if k == "template_attention" else int(v)) for k, v in kv.items()})
    model = well_conditioned(build_model(config, seed=21).eval())
    g1, _ = export_graphs(model, tmp_path / "self.onnx")
    shape = ort.InferenceSession(str(g1), providers=["CPUExecutionProvider"]).get_inputs()[0].shape
    assert shape == [1, config.template_token_rows, config.embed_dim]
    parity(model, g1, seeds=[8, 9])


def test_metadata_and_shared_model_id(edge_export):
    _, g1 = edge_export
    m1, m2 = onnx.load(str(g1)), onnx.load(ntc_path_for(str(g1)))
    p1 = {p.key: p.value for p in m1.metadata_props}
    p2 = {p.key: p.value for p in m2.metadata_props}
    assert p1["matrack_rt.model_id"] == p2["matrack_rt.model_id"]
    assert p1["matrack_rt.role"] == "backbone_head" and p2["matrack_rt.role"] == "ntc"
    for key, value in (("config_name", "edge"), ("search_size", "128"), ("template_size", "64"),
                       ("output_stride", "16"), ("update_low", "0.5"), ("update_high", "1.0"),
                       ("search_min_side", "0"), ("template_min_side", "0")):
        assert p1[f"matrack_rt.{key}"] == value
    # the graphs name their stem and its pretrained weights, and their cost
    assert p1["matrack_rt.stem"].startswith("mobilenet_v2: torchvision MobileNetV2, ImageNet-1k")
    assert "sha256 b03531047ffacf1e" in p1["matrack_rt.stem"]
    assert 0.5 < float(p1["matrack_rt.gflops"]) < 1.5
    g1, g2 = float(p1["matrack_rt.gflops_graph1"]), float(p1["matrack_rt.gflops_graph2"])
    assert abs(g1 + g2 - float(p1["matrack_rt.gflops"])) <= 0.0011 and g1 > g2 > 0
    assert 17 <= m1.opset_import[0].version <= 20
    onnx.checker.check_model(m1, full_check=True)
    def shapes(m):
        return {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input}

    # graph 1: the cached template tokens (2 x 16 ordinary + 2 x 9 O-patch tokens, 192 wide) and the search crop
    assert shapes(m1) == {"template_tokens": [1, 50, 192], "search": [1, 128, 128, 3]}
    assert shapes(m2) == {"search_tokens": [1, 64, 192], "dynamic_tokens": [1, 16, 192],
                          "template_static": [1, 64, 64, 3], "template_dynamic": [1, 64, 64, 3]}
    assert [o.name for o in m2.graph.output] == ["confidence", "template_tokens"]


def test_export_leaves_model_in_eval_and_ids_differ_between_weights(tmp_path):
    a = build_model(MICRO, seed=0)
    g1a, _ = export_graphs(a, tmp_path / "a.onnx")
    assert not a.training
    b = build_model(MICRO, seed=1)
    g1b, _ = export_graphs(b, tmp_path / "b.onnx")
    ida = {p.key: p.value for p in onnx.load(str(g1a)).metadata_props}["matrack_rt.model_id"]
    idb = {p.key: p.value for p in onnx.load(str(g1b)).metadata_props}["matrack_rt.model_id"]
    assert ida != idb


def test_bad_opset_rejected(tmp_path):
    with pytest.raises(ValueError, match="17..20"):
        export_graphs(build_model(MICRO, seed=0), tmp_path / "x.onnx", opset=23)


@pytest.mark.slow
def test_base_parity(tmp_path):
    model = well_conditioned(build_model("base", seed=0).eval())
    g1, _ = export_graphs(model, tmp_path / "base.onnx")
    parity(model, g1, seeds=[1, 2])


def _export_cli(argv):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "export" / "export_onnx.py"
    spec = importlib.util.spec_from_file_location("export_onnx", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main(argv)


@pytest.mark.parametrize("band, ok", [("0.3,0.8", True), ("0.8,0.3", False), ("0.5", False), ("a,b", False)])
def test_export_cli_update_band(tmp_path, micro_export, band, ok):
    from matrack_rt.model import save_checkpoint

    model, _ = micro_export
    save_checkpoint(tmp_path / "m.pt", model)
    argv = ["--checkpoint", str(tmp_path / "m.pt"), "--out", str(tmp_path / "out"), "--update-band", band]
    if not ok:
        with pytest.raises(SystemExit):
            _export_cli(argv)
        assert not (tmp_path / "out").exists()  # nothing half-written
        return
    assert _export_cli(argv) == 0
    for f in ("matrack_micro.onnx", "matrack_micro.ntc.onnx"):
        props = {p.key: p.value for p in onnx.load(str(tmp_path / "out" / f)).metadata_props}
        assert (props["matrack_rt.update_low"], props["matrack_rt.update_high"]) == ("0.3", "0.8")


def _quantize_module():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "export" / "quantize.py"
    spec = importlib.util.spec_from_file_location("quantize", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# tol: how far the maps may move on random crops; the static variants' activation ranges come from
# only 8 calibration frames here, so they get a looser bound (shipped variants are judged by AUC drift)
@pytest.mark.parametrize("variant, precision, suffix, int8_ops, tol", [
    ("dynamic", "int8-dynamic", "int8", {"DynamicQuantizeMatMul", "MatMulInteger"}, 0.05),
    ("per_channel", "int8-dynamic-per-channel", "int8", {"DynamicQuantizeMatMul", "MatMulInteger"}, 0.05),
    ("gates", "int8-dynamic+fp32-gates", "int8", {"DynamicQuantizeMatMul", "MatMulInteger"}, 0.05),
    ("head", "int8-dynamic+static-head", "int8", {"QLinearConv"}, 0.1),
    ("hybrid", "int8-hybrid", "int8h", {"QLinearConv"}, 0.1),
    ("static", "int8-static-qdq", "int8s", {"QuantizeLinear"}, 0.1),
])
def test_int8_variants_keep_metadata_and_the_maps(tmp_path, edge_export, variant, precision, suffix, int8_ops, tol):
    import shutil

    from matrack_rt.session import OnnxModel, encode_templates

    _, g1 = edge_export
    src = tmp_path / "edge.onnx"
    shutil.copyfile(g1, src)
    shutil.copyfile(g1.with_name("edge.ntc.onnx"), tmp_path / "edge.ntc.onnx")
    q = _quantize_module()
    out = {"dynamic": lambda: q.int8_dynamic(src), "per_channel": lambda: q.int8_dynamic(src, True),
           "gates": lambda: q.int8_dynamic(src, fp32_gates=True),
           "head": lambda: q.int8_dynamic(src, static_convs=("head",), calib_frames=8),
           "hybrid": lambda: q.int8_hybrid(src, calib_frames=8), "static": lambda: q.int8_static(src, 8)}[variant]()
    assert out.name == f"edge.{suffix}.onnx" and not out.with_name(f"edge.{suffix}.ntc.onnx").exists()
    assert OnnxModel(out).ntc_path == tmp_path / "edge.ntc.onnx"  # the variant shares the fp32 graph's NTC
    nodes = onnx.load(str(out)).graph.node
    assert {n.op_type for n in nodes} & int8_ops
    if variant == "hybrid":  # the stem's convolutions in int8, the head's in fp32, the MatMuls dynamic
        assert all("/head/" in n.name for n in nodes if n.op_type == "Conv")
        assert any(n.op_type == "QLinearConv" and "/patch_embed/" in n.name for n in nodes)
        assert {n.op_type for n in nodes} & {"DynamicQuantizeMatMul", "MatMulInteger"}
    if variant == "gates":  # the AKTG's MatMuls stay fp32, every other weight MatMul is int8
        ints = [n for n in nodes if n.op_type == "MatMulInteger"]
        assert ints and not any(g in n.name for n in ints for g in ("/aktg/", "/local/"))
        assert any(n.op_type in ("MatMul", "Gemm") and "/aktg/" in n.name for n in nodes)
        assert any("/attn/qkv/" in n.name for n in ints) and any("/mlp/" in n.name for n in ints)
    if variant == "head":  # the reverse: every head conv in int8, the stem's in fp32
        assert all("/patch_embed/" in n.name for n in nodes if n.op_type == "Conv")
        assert sum(n.op_type == "QLinearConv" and "/head/" in n.name for n in nodes) == 5
        assert {n.op_type for n in nodes} & {"DynamicQuantizeMatMul", "MatMulInteger"}
    fp32, int8 = OnnxModel(src), OnnxModel(out)
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["matrack_rt.precision"] == precision
    assert int8.metadata.model_id == fp32.metadata.model_id  # the same weights, another precision
    rng = np.random.default_rng(7)
    m = fp32.metadata
    zs, zd = (rng.integers(0, 256, (1, m.template_size, m.template_size, 3), dtype=np.uint8) for _ in range(2))
    x = rng.integers(0, 256, (1, m.search_size, m.search_size, 3), dtype=np.uint8)
    a = fp32.run_graph1(encode_templates(fp32, zs, zd), x)
    b = int8.run_graph1(encode_templates(int8, zs, zd), x)
    # quantized, so not exact: the maps stay close (the shipped variants are judged by AUC drift)
    for k in ("score_map", "size_map", "offset_map"):
        assert np.abs(a[k] - b[k]).max() < tol, k
        assert not np.array_equal(a[k], b[k])  # it did quantize something


def _maps(rng, f=8, peak=(3, 4), size=0.25, offset=0.5):
    """Graph-1 outputs with one clear peak at cell ``peak`` (row, column) over fresh random clutter."""
    score = rng.uniform(0, 0.3, (1, 1, f, f)).astype(np.float32)
    score[0, 0, peak[0], peak[1]] = 0.9
    return {"score_map": score, "size_map": np.full((1, 2, f, f), size, np.float32),
            "offset_map": np.full((1, 2, f, f), offset, np.float32)}


@pytest.mark.parametrize("change, mean_iou, moved", [
    ({}, 1.0, 0.0),                                   # the same maps
    ({"size": 0.25 * 1.1}, 1 / 1.21, 0.0),            # boxes 10% wider and taller: IoU 1/1.21
    ({"peak": (3, 6)}, 0.0, 1.0),                     # the peak moved two cells (wider than the box)
    # a third of a cell (1/24 of the crop) right and down: a 0.25-wide box keeps IoU (5/24)^2 / (1/8 - (5/24)^2)
    ({"offset": 0.5 + 1 / 3}, (5 / 24) ** 2 / (1 / 8 - (5 / 24) ** 2), 0.0),
])
def test_crop_fidelity_reads_how_far_the_variants_box_moved(change, mean_iou, moved):
    q = _quantize_module()
    rng = np.random.default_rng()
    ref, var = [], []
    for _ in range(5):
        seed = int(rng.integers(1 << 30))
        ref.append(_maps(np.random.default_rng(seed)))
        var.append(_maps(np.random.default_rng(seed), **change))
    out = q.crop_fidelity(ref, var, None)
    assert out["crops"] == 5 and out["moved"] == moved
    assert out["mean_iou"] == pytest.approx(mean_iou, abs=1e-4)
    assert out["mean_abs_score_change"] == pytest.approx(0.0, abs=1e-6)  # the peak score did not change
    with pytest.raises(ValueError, match="same non-zero number"):
        q.crop_fidelity(ref, var[:-1], None)


def test_quantize_fidelity_compares_variants_and_refuses_a_missing_file(tmp_path, edge_export, capsys):
    import json
    import shutil

    _, g1 = edge_export
    src = tmp_path / "edge.onnx"
    shutil.copyfile(g1, src)
    shutil.copyfile(g1.with_name("edge.ntc.onnx"), tmp_path / "edge.ntc.onnx")
    q = _quantize_module()
    int8 = q.int8_dynamic(src)
    with pytest.raises(SystemExit, match="no such variant"):
        q.main([str(src), "--fidelity", str(int8), str(tmp_path / "absent.onnx"), "--calib-frames", "6"])
    out = tmp_path / "fid.json"
    assert q.main([str(src), "--fidelity", str(src), str(int8), "--calib-frames", "6", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["variants"]
    assert res[str(src)]["mean_iou"] == 1.0 and res[str(src)]["moved"] == 0.0  # fp32 against itself
    assert res[str(int8)]["crops"] == 6 and res[str(int8)]["mean_abs_score_change"] > 0  # it did quantize
    assert "moved" in capsys.readouterr().out


@pytest.mark.parametrize("scopes", ["neck", "head,neck", "stem,,tail"])
def test_quantize_refuses_an_unknown_conv_scope_before_writing(tmp_path, edge_export, scopes):
    import shutil

    _, g1 = edge_export
    src = tmp_path / "edge.onnx"
    shutil.copyfile(g1, src)
    with pytest.raises(SystemExit):
        _quantize_module().main([str(src), "--int8-dynamic", "--static-convs", scopes])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["edge.onnx"]


@pytest.mark.parametrize("key", ["search_min_side", "template_min_side"])
@pytest.mark.parametrize("value, expected", [(None, 0), ("24", 24), ("-1", "< 0"), ("x", "malformed")])
def test_region_floors_are_read_from_the_metadata_and_absent_means_off(edge_export, key, value, expected):
    from matrack_rt.errors import ModelFileError
    from matrack_rt.session import ModelMetadata

    _, g1 = edge_export
    base = {p.key: p.value for p in onnx.load(str(g1), load_external_data=False).metadata_props}
    base.pop(f"matrack_rt.{key}")  # a file exported before the key existed
    props = base if value is None else {**base, f"matrack_rt.{key}": value}
    if isinstance(expected, str):
        with pytest.raises(ModelFileError, match=expected):
            ModelMetadata.from_props(props, "test")
    else:
        assert getattr(ModelMetadata.from_props(props, "test"), key) == expected


@pytest.mark.parametrize("options, expected", [
    (["--lost-threshold", "0.25", "--lost-search", "1.5,3,2"], (0.25, (1.5, 3.0, 2))),
    ([], (None, None)),
    (["--lost-search", "1.5,3"], "GROWTH,MAX_SCALE,DELAY"),
    (["--lost-search", "0.5,3,0"], "growth must be"),
    (["--lost-search", "1.5,3,x"], "GROWTH,MAX_SCALE,DELAY"),
    (["--lost-threshold", "1.5"], "lost-threshold"),
])
def test_export_command_stores_the_lost_target_handling(options, expected, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    from matrack_rt import OnnxModel
    from matrack_rt.model import save_checkpoint

    spec = importlib.util.spec_from_file_location("export_onnx", Path(__file__).parents[2] / "export" / "export_onnx.py")
    export_onnx = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(export_onnx)
    save_checkpoint(tmp_path / "micro.pt", build_model(MICRO, seed=5).eval())
    argv = ["--checkpoint", str(tmp_path / "micro.pt"), "--out", str(tmp_path / "out"), *options]
    if isinstance(expected, str):
        with pytest.raises(SystemExit):
            export_onnx.main(argv)
        assert expected in capsys.readouterr().err
        assert not (tmp_path / "out").exists()  # refused before anything was written
        return
    assert export_onnx.main(argv) == 0
    meta = OnnxModel(tmp_path / "out" / "matrack_micro.onnx").metadata
    search = meta.lost_search
    assert (meta.lost_threshold, search and (search.growth, search.max_scale, search.delay)) == expected


@pytest.mark.parametrize("flag, key, field, default", [
    ("--window-power", "matrack_rt.window_power", "window_power", 1.0),
    ("--motion-lead", "matrack_rt.motion_lead", "motion_lead", 0.0),
])
@pytest.mark.parametrize("value, stored", [(None, None), ("0.5", "0.5"), ("0", "0.0"), ("-0.5", False),
                                           ("inf", False), ("nan", False)])
def test_export_cli_runtime_settings(tmp_path, micro_export, flag, key, field, default, value, stored, capsys):
    from matrack_rt import OnnxModel
    from matrack_rt.model import save_checkpoint

    model, _ = micro_export
    save_checkpoint(tmp_path / "m.pt", model)
    argv = ["--checkpoint", str(tmp_path / "m.pt"), "--out", str(tmp_path / "out")]
    argv += [] if value is None else [f"{flag}={value}"]
    if stored is False:
        with pytest.raises(SystemExit):
            _export_cli(argv)
        assert f"{flag}: {field} must be" in capsys.readouterr().err
        assert not (tmp_path / "out").exists()  # refused before anything is written
        return
    assert _export_cli(argv) == 0
    for f in ("matrack_micro.onnx", "matrack_micro.ntc.onnx"):
        props = {p.key: p.value for p in onnx.load(str(tmp_path / "out" / f)).metadata_props}
        assert props.get(key) == stored  # not stored unless asked: older files keep their meaning
    g1 = OnnxModel(str(tmp_path / "out" / "matrack_micro.onnx"), providers=["CPUExecutionProvider"])
    assert getattr(g1.metadata, field) == (default if stored is None else float(stored))
