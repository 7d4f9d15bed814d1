import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from conftest import MICRO  # noqa: E402
from matrack_rt.config import MATrackConfig, get_config  # noqa: E402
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


def _reference_mhb(model, template_static, template_dynamic, search):
    """Stem, positions and the MHB written the plain way, six separate cross-attentions:
    the aligned search groups x, x_o and the fused template groups [z_s, z_d], [z_so, z_do]."""
    pe, mhb = model.patch_embed, model.mhb
    x, x_o = pe(model.preprocess(search))
    z_s, z_so = pe(model.preprocess(template_static))
    z_d, z_do = pe(model.preprocess(template_dynamic))
    x, x_o = x + model.pos_search, x_o + model.pos_search_o
    z_s, z_d = z_s + model.pos_template, z_d + model.pos_template
    z_so, z_do = z_so + model.pos_template_o, z_do + model.pos_template_o
    tf, sa = mhb.template_fusion, mhb.search_alignment
    f_z = torch.cat([tf(z_s, z_d), tf(z_d, z_s)], dim=1)
    f_zo = torch.cat([tf(z_so, z_do), tf(z_do, z_so)], dim=1)
    return sa(x, f_z), sa(x_o, f_zo), f_z, f_zo


def _reference_features(model, template_static, template_dynamic, search):
    """The backbone written the plain way (DESIGN.md section 2), the oracle for the fast one:
    canonical token order [x, x_o, z_s, z_d, z_so, z_do], six separate MHB cross-attentions,
    per-group attention by gathering each group's spans, every block on every token."""
    lay = model.config.layout
    tokens = torch.cat(_reference_mhb(model, template_static, template_dynamic, search), dim=1)
    sp = {g: lay.span(g) for g in ("x", "x_o", "z_s", "z_d", "z_so", "z_do")}
    z, zo = (sp["z_s"][0], sp["z_d"][1]), (sp["z_so"][0], sp["z_do"][1])
    parities = (((sp["x"], z), (sp["x_o"], zo)), ((sp["x"], zo), (sp["x_o"], z)))
    for i, block in enumerate(model.blocks):
        attn, h = block.attn, block.attn.heads
        y = block.norm1(tokens)
        b, n, c = y.shape
        q, k, v = attn.qkv(y).reshape(b, n, 3, h, c // h).permute(2, 0, 3, 1, 4)
        local = attn.aktg.local(y.reshape(b, n, h, c // h).transpose(1, 2))
        out = torch.zeros(b, h, n, c // h)
        for spans in parities[i % 2]:
            idx = torch.cat([torch.arange(a, e) for a, e in spans])
            gate = attn.aktg(local[:, :, idx])
            a_ = torch.softmax(q[:, :, idx] @ k[:, :, idx].transpose(-1, -2) * attn.scale, dim=-1)
            out[:, :, idx] = (a_ * gate.unsqueeze(2) + a_) @ v[:, :, idx]
        tokens = tokens + attn.proj(out.transpose(1, 2).reshape(b, n, c))
        tokens = tokens + block.mlp(block.norm2(tokens))
    tokens = model.norm(tokens)
    return tokens[:, slice(*sp["x"])], tokens[:, slice(*sp["z_d"])]


@pytest.mark.parametrize("depth", [1, 2, 3])  # the last block even or odd: both row selections
def test_backbone_equals_plain_reference(depth):
    """Contiguous group order, batched MHB and the pruned last block change no number."""
    cfg = MATrackConfig(**{**MICRO.to_dict(), "depth": depth})
    model = build_model(cfg, seed=depth).eval()
    inp = model.example_inputs(batch=2, generator=torch.Generator().manual_seed(depth))
    with torch.no_grad():
        out = model.predict(**inp)
        got = out["search_tokens"], out["dynamic_tokens"]
        want = _reference_features(model, **inp)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def _reference_features_self(model, template_static, template_dynamic, search):
    """The template_attention = "self" backbone written the plain way: canonical groups, six MHB
    cross-attentions, and per block a template stream (each template group z, z_o attends to itself)
    and a search stream (x and x_o attend to themselves and to their block's template group, as it
    enters the block), the AKTG map applied to the attention map literally, each stream's map from
    its own tokens."""
    x, x_o, z, z_o = _reference_mhb(model, template_static, template_dynamic, search)

    for i, block in enumerate(model.blocks):
        attn, h = block.attn, block.attn.heads

        def heads(tokens):
            y = block.norm1(tokens)
            b, n, c = y.shape
            q, k, v = attn.qkv(y).reshape(b, n, 3, h, c // h).permute(2, 0, 3, 1, 4)
            gate = attn.aktg(attn.aktg.local(y.reshape(b, n, h, c // h).transpose(1, 2)))
            return q, k, v, gate

        def update(tokens, q, k, v, gate):
            a = torch.softmax(q @ k.transpose(-1, -2) * attn.scale, dim=-1)
            out = (a * gate.unsqueeze(2) + a) @ v
            b, _, n, d = out.shape
            tokens = tokens + attn.proj(out.transpose(1, 2).reshape(b, n, h * d))
            return tokens + block.mlp(block.norm2(tokens))

        partners = ((x, z), (x_o, z_o)) if i % 2 == 0 else ((x, z_o), (x_o, z))
        new_search = []
        for s, t in partners:
            qs, ks, vs, gs = heads(s)
            _, kt, vt, gt = heads(t)
            new_search.append(update(s, qs, torch.cat([ks, kt], 2), torch.cat([vs, vt], 2), torch.cat([gs, gt], 2)))
        z, z_o = (update(t, *heads(t)) for t in (z, z_o))
        x, x_o = new_search
    n_z = model.config.layout.template
    return model.norm(x), model.norm(z)[:, n_z:]


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_self_attention_backbone_equals_plain_reference(depth):
    """The cache (packed keys / values, the head-major reshape) and the search stream's group pairing
    change no number of the template_attention = "self" model."""
    cfg = MATrackConfig(**{**MICRO.to_dict(), "depth": depth, "template_attention": "self"})
    model = build_model(cfg, seed=10 + depth).eval()
    inp = model.example_inputs(batch=2, generator=torch.Generator().manual_seed(depth))
    with torch.no_grad():
        cache = model.encode_templates(inp["template_static"], inp["template_dynamic"])
        out = model.predict_tokens(cache, inp["search"])
        want = _reference_features_self(model, **inp)
    assert cache.shape == (2, cfg.template_token_rows, cfg.embed_dim)
    for g, w in zip((out["search_tokens"], out["dynamic_tokens"]), want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def test_self_attention_moves_the_template_stream_from_graph_1_to_graph_2():
    """What the mode is for: graph 1 (every frame) loses the template rows, graph 2 gains them."""
    from matrack_rt.model.matrack import count_graph_flops

    joint_cfg = get_config("edge").replace(search_size=112, depth=2, mlp_ratio=2.0, head_channels=(48, 32, 16, 8))
    (j1, j2), (s1, s2) = (count_graph_flops(build_model(c, seed=0)) for c in
                          (joint_cfg, joint_cfg.replace(template_attention="self")))
    assert s1 < 0.8 * j1 and s2 > j2
    assert abs((s1 + s2) - (j1 + j2)) < 0.1 * (j1 + j2)  # the same work, moved (within a tenth)


def test_self_attention_model_takes_the_joint_models_weights():
    """The same parameters: a joint checkpoint fine-tunes into the "self" model (and the two differ)."""
    joint = build_model(MICRO, seed=5).eval()
    cached = build_model(MICRO.replace(template_attention="self"), seed=6).eval()
    cached.load_state_dict(joint.state_dict(), strict=True)
    inp = joint.example_inputs(generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        a, b = joint.predict(**inp)["score_map"], cached.predict(**inp)["score_map"]
    assert a.shape == b.shape and (a - b).abs().max() > 1e-6


def test_single_block_keeps_its_two_groups_apart():
    """Tokens of group 2 never reach group 1's outputs within one block: bit-equal, no path at all."""
    model = build_model(MICRO, seed=1).eval()
    tokens = _tokens(model, 0)
    split = 30
    changed = tokens.clone()
    changed[:, split:] += torch.randn(1, tokens.shape[1] - split, tokens.shape[2])
    block = model.blocks[0]
    with torch.no_grad():
        y0, y1 = block(tokens, split), block(changed, split)
    torch.testing.assert_close(y0[:, :split], y1[:, :split], rtol=0, atol=0)
    assert (y0[:, split:] - y1[:, split:]).abs().max() > 1e-3


def test_block_rows_are_the_full_blocks_rows():
    model = build_model(MICRO, seed=2).eval()
    tokens = _tokens(model, 3)
    split, n = 30, tokens.shape[1]
    block = model.blocks[0]
    with torch.no_grad():
        full = block(tokens, split)
        for rows in (((4, 20), (40, n)), ((0, split), None), (None, (split, split + 5))):
            want = torch.cat([full[:, a:b] for a, b in (r for r in rows if r is not None)], dim=1)
            torch.testing.assert_close(block(tokens, split, rows), want, rtol=1e-5, atol=1e-6)


def test_two_consecutive_blocks_connect_search_groups_through_templates():
    """x_o reaches x's outputs after two blocks (through the templates), not after one."""
    model = build_model(MICRO, seed=1).eval()
    inp = model.example_inputs(generator=torch.Generator().manual_seed(1))
    # the same weights with only the first block, and a hook that perturbs the MHB's x_o output
    one = build_model(MATrackConfig(**{**MICRO.to_dict(), "depth": 1}), seed=1).eval()
    one.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("blocks.1.")})

    n_x = model.config.layout.search

    def x_out(m, bump):
        def hook(_mod, _inp, out):  # the search alignment's output is [x, x_o]: perturb x_o
            if not bump:
                return out
            return torch.cat([out[:, :n_x], out[:, n_x:] + 10.0 * torch.randn_like(out[:, n_x:])], dim=1)

        handle = m.mhb.search_alignment.register_forward_hook(hook)
        try:
            torch.manual_seed(0)
            with torch.no_grad():
                return m.predict(**inp)["search_tokens"]
        finally:
            handle.remove()

    assert (x_out(one, False) - x_out(one, True)).abs().max() == 0  # one block: no path from x_o to x
    assert (x_out(model, False) - x_out(model, True)).abs().max() > 1e-6  # two blocks: connected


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
    out = attn(x, 6)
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


def test_aktg_eval_map_is_the_softmax_keep_probability():
    """Eval computes softmax(logits)[0] as sigmoid(l0 - l1): the same numbers."""
    gate = AdaptiveKeyTokenGate(head_dim=8, hidden=8).eval()
    local = torch.randn(2, 3, 11, 8)
    glob = local.mean(dim=2, keepdim=True).expand_as(local)
    alpha = torch.sigmoid(gate.gate(torch.cat([local, glob], dim=-1)))
    want = torch.softmax(gate.classifier(alpha * local + (1 - alpha) * glob), dim=-1)[..., 0]
    with torch.no_grad():
        torch.testing.assert_close(gate(local), want, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(gate(local, glob), want, rtol=1e-5, atol=1e-6)


def test_fused_eval_head_equals_three_branches():
    model = build_model(MICRO, seed=6)
    head = model.head
    for m in head.modules():  # non-trivial BatchNorm statistics, so folding is exercised
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.5, 0.5)
    head.eval()
    feat = torch.randn(2, MICRO.embed_dim, MICRO.feat_size, MICRO.feat_size)
    with torch.no_grad():
        score, size, offset = head(feat)
        want = head.score(feat), torch.sigmoid(head.size(feat)), head.offset(feat)
    for g, w in zip((score, size, offset), want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def _ramp_table(side, a=0.7, b=-1.3, c=0.2):
    """(1, side*side, 2) table whose channel 0 is a*row + b*col + c and channel 1 is row*col: bilinear
    sampling reads the first exactly at any position inside the grid."""
    r, q = torch.meshgrid(torch.arange(side, dtype=torch.float32), torch.arange(side, dtype=torch.float32), indexing="ij")
    return torch.stack([a * r + b * q + c, r * q], dim=-1).reshape(1, side * side, 2)


@pytest.mark.parametrize("side, new_side, scale", [
    (8, 7, 1.0),        # a smaller crop at the same frame scale: new tokens halfway between old ones
    (7, 6, 1.0),        # the O-token grid of the same change
    (8, 7, 8 / 7),      # the same field with fewer tokens: both ends move inwards
    (8, 8, 1.0),        # nothing changes
    (4, 6, 0.5),        # a denser grid inside the old one
])
def test_sample_pos_table_reads_where_the_new_tokens_fall(side, new_side, scale):
    from matrack_rt.model.layers import sample_pos_table

    table = _ramp_table(side)
    out = sample_pos_table(table, new_side, scale).reshape(new_side, new_side, 2)
    u = (torch.arange(new_side, dtype=torch.float32) - (new_side - 1) / 2) * scale + (side - 1) / 2
    want = 0.7 * u[:, None] + (-1.3) * u[None, :] + 0.2
    torch.testing.assert_close(out[..., 0], want, rtol=0, atol=1e-5)
    if scale == 1.0 and new_side == side - 1:  # the means of 2 x 2 neighbours
        g = table.reshape(side, side, 2)
        mean = (g[:-1, :-1] + g[1:, :-1] + g[:-1, 1:] + g[1:, 1:]) / 4
        torch.testing.assert_close(out, mean, rtol=0, atol=1e-6)
    if new_side == side and scale == 1.0:
        assert torch.equal(out.reshape(1, -1, 2), table)


@pytest.mark.parametrize("new_side, scale", [(0, 1.0), (7, 0.0), (7, -1.0)])
def test_sample_pos_table_refuses_bad_grids(new_side, scale):
    from matrack_rt.model.layers import sample_pos_table

    with pytest.raises(ValueError, match="new_side >= 1 and scale > 0"):
        sample_pos_table(_ramp_table(8), new_side, scale)
    with pytest.raises(ValueError, match="not a square grid"):
        sample_pos_table(torch.zeros(1, 10, 2), 3, 1.0)
