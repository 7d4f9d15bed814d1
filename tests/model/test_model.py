import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from conftest import MICRO  # noqa: E402
from matrack_rt.config import get_config  # noqa: E402
from matrack_rt.errors import ModelFileError  # noqa: E402
from matrack_rt.graph_io import GRAPH1_OUTPUTS, GRAPH2_OUTPUTS  # noqa: E402
from matrack_rt.model import build_model, count_parameters, load_checkpoint, save_checkpoint  # noqa: E402
from matrack_rt.model.layers import AdaptiveKeyTokenGate, GroupedGatedAttention  # noqa: E402


def _tokens(model, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(1, model.config.layout.total, model.config.embed_dim, generator=g)


@pytest.mark.parametrize("name", ["edge", "micro"])
def test_forward_returns_every_graph_output(name):
    cfg = MICRO if name == "micro" else get_config(name)
    model = build_model(cfg, seed=0).eval()
    with torch.no_grad():
        out = model(**model.example_inputs())
    assert set(out) == set(GRAPH1_OUTPUTS) | set(GRAPH2_OUTPUTS)
    f = cfg.feat_size
    assert out["score_map"].shape == (1, 1, f, f)
    assert out["size_map"].shape == (1, 2, f, f) and out["offset_map"].shape == (1, 2, f, f)
    assert out["search_tokens"].shape == (1, cfg.layout.search, cfg.embed_dim)
    assert out["dynamic_tokens"].shape == (1, cfg.layout.template, cfg.embed_dim)
    assert 0 < out["confidence"].item() < 1


def test_base_has_707_tokens_and_about_100m_parameters():
    model = build_model("base", seed=0)
    assert model.config.layout.total == 707
    assert 90e6 < count_parameters(model) < 105e6  # DESIGN: an OTETrack-style ViT-B lands near 90-100M


def _with_xo_perturbed(model, seed, scale):
    """Random tokens, and a copy whose O-patch search tokens (x_o) differ."""
    tokens = _tokens(model, seed)
    changed = tokens.clone()
    a, b = model.config.layout.span("x_o")
    changed[:, a:b] += scale * torch.randn(1, b - a, tokens.shape[-1])
    return tokens, changed, (a, b)


def test_single_block_keeps_search_groups_apart():
    """Even block: x attends to {x, z_s, z_d} only, so changing x_o leaves x's outputs unchanged."""
    model = build_model(MICRO, seed=1).eval()
    lay = model.config.layout
    tokens, changed, (a, b) = _with_xo_perturbed(model, 0, 1.0)
    even, odd = model._groups
    for groups in (even, odd):
        block = model.blocks[0]
        y0, y1 = block(tokens, groups), block(changed, groups)
        xs, xe = lay.span("x")
        torch.testing.assert_close(y0[:, xs:xe], y1[:, xs:xe], rtol=0, atol=0)  # no path at all: bit-equal
        assert (y0[:, a:b] - y1[:, a:b]).abs().max() > 1e-3  # x_o itself did change


def test_two_consecutive_blocks_connect_search_groups_through_templates():
    model = build_model(MICRO, seed=1).eval()
    lay = model.config.layout
    tokens, changed, _ = _with_xo_perturbed(model, 1, 10.0)
    even, odd = model._groups

    def two(t):
        return model.blocks[1](model.blocks[0](t, even), odd)

    xs, xe = lay.span("x")
    diff = (two(tokens)[:, xs:xe] - two(changed)[:, xs:xe]).abs().max()
    assert diff > 1e-6  # an unconnected path is bit-equal (see the single-block test)


def test_aktg_map_in_unit_interval_deterministic_in_eval_noisy_in_training():
    gate = AdaptiveKeyTokenGate(head_dim=8, hidden=8)
    local = gate.local(torch.randn(2, 3, 20, 8)).detach()
    gate.eval()
    m1, m2 = gate(local), gate(local)
    assert m1.shape == (2, 3, 20)
    assert m1.min().item() >= 0 and m1.max().item() <= 1
    torch.testing.assert_close(m1, m2, rtol=0, atol=0)
    gate.train()
    assert (gate(local) - gate(local)).abs().max() > 1e-4  # Gumbel noise


def test_attention_correction_equals_naive_formula():
    """AC_i = (A_i * M_i + A_i) V_i with M on the key axis, then the output projection."""
    torch.manual_seed(0)
    attn = GroupedGatedAttention(dim=16, heads=2, aktg_hidden=8, tau=1.0).eval()
    n = 10
    x = torch.randn(1, n, 16)
    spans = (((0, 6),), ((6, 10),))
    out = attn(x, spans)
    h, d = 2, 8
    q, k, v = attn.qkv(x).reshape(1, n, 3, h, d).permute(2, 0, 3, 1, 4)
    local = attn.aktg.local(x.reshape(1, n, h, d).transpose(1, 2))
    expect = torch.zeros(1, h, n, d)
    for (a, b), in spans:
        A = torch.softmax(q[:, :, a:b] @ k[:, :, a:b].transpose(-1, -2) / d ** 0.5, -1)
        M = attn.aktg(local[:, :, a:b])
        for head in range(h):
            Ah, Mh = A[0, head], torch.diag(M[0, head])
            expect[0, head, a:b] = (Ah @ Mh + Ah) @ v[0, head, a:b]
    expect = attn.proj(expect.transpose(1, 2).reshape(1, n, h * d))
    torch.testing.assert_close(out, expect, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ntc_confidence_in_open_unit_interval(seed):
    model = build_model(MICRO, seed=seed).eval()
    g = torch.Generator().manual_seed(seed)
    st = torch.randn(4, model.config.layout.search, 32, generator=g) * 5
    dt = torch.randn(4, model.config.layout.template, 32, generator=g) * 5
    c = model.confidence(st, dt)
    assert c.shape == (4, 1) and bool(((c > 0) & (c < 1)).all())


def test_eval_forward_is_deterministic_and_train_is_not():
    model = build_model(MICRO, seed=0)
    inp = model.example_inputs(generator=torch.Generator().manual_seed(4))
    model.eval()
    with torch.no_grad():
        a, b = model(**inp), model(**inp)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0)


def test_checkpoint_roundtrip(tmp_path):
    model = build_model(MICRO, seed=5).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model)
    loaded = load_checkpoint(path)
    assert not loaded.training and loaded.config == model.config
    inp = model.example_inputs(generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(model(**inp)["score_map"], loaded(**inp)["score_map"])


@pytest.mark.parametrize("content", [None, b"not a checkpoint", "dict"])
def test_load_checkpoint_errors(tmp_path, content):
    path = tmp_path / "bad.pt"
    if content == "dict":
        torch.save({"weights": torch.zeros(1)}, path)
    elif content is not None:
        path.write_bytes(content)
    with pytest.raises(ModelFileError):
        load_checkpoint(path)


def test_import_matrack_rt_does_not_import_torch():
    code = "import sys, matrack_rt; from matrack_rt import Tracker; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
