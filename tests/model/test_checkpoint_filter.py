import pytest

torch = pytest.importorskip("torch")

from conftest import MICRO  # noqa: E402
from matrack_rt.model import build_model, load_pretrained_vit  # noqa: E402


def _vit_state(dim=32, depth=3, grid=14, cls=True, prefix=""):
    sd = {
        "cls_token": torch.randn(1, 1, dim),
        "pos_embed": torch.randn(1, grid * grid + int(cls), dim),
        "patch_embed.proj.weight": torch.randn(dim, 3, 16, 16),
        "patch_embed.proj.bias": torch.randn(dim),
        "norm.weight": torch.randn(dim), "norm.bias": torch.randn(dim),
        "head.weight": torch.randn(10, dim),
    }
    for i in range(depth):
        for name, shape in (("norm1.weight", (dim,)), ("norm1.bias", (dim,)), ("attn.qkv.weight", (3 * dim, dim)),
                            ("attn.qkv.bias", (3 * dim,)), ("attn.proj.weight", (dim, dim)), ("attn.proj.bias", (dim,)),
                            ("norm2.weight", (dim,)), ("norm2.bias", (dim,)), ("mlp.fc1.weight", (4 * dim, dim)),
                            ("mlp.fc1.bias", (4 * dim,)), ("mlp.fc2.weight", (dim, 4 * dim)), ("mlp.fc2.bias", (dim,))):
            sd[f"blocks.{i}.{name}"] = torch.randn(*shape)
    return {prefix + k: v for k, v in sd.items()}


@pytest.mark.parametrize(
    "wrap",
    [
        lambda sd: sd,  # timm / MAE naming
        lambda sd: {"model": sd},  # MAE's checkpoint wrapper
        lambda sd: {"net": {"backbone." + k: v for k, v in sd.items()}},  # OSTrack / OTETrack
        lambda sd: {"module.backbone." + k: v for k, v in sd.items()},  # DDP-saved OSTrack
    ],
)
def test_vit_weights_load_into_the_ovit(wrap):
    model = build_model(MICRO, seed=0)
    src = _vit_state()
    report = load_pretrained_vit(model, wrap(src))
    torch.testing.assert_close(model.patch_embed.proj.weight, src["patch_embed.proj.weight"])
    torch.testing.assert_close(model.blocks[1].attn.qkv.weight, src["blocks.1.attn.qkv.weight"])
    torch.testing.assert_close(model.norm.weight, src["norm.weight"])
    # positional tables resampled to each group's grid (4x4, 3x3, 2x2, 1x1 for micro)
    assert model.pos_search.shape == (1, 16, 32) and model.pos_template_o.shape == (1, 1, 32)
    assert "pos_search" not in report.missing and "pos_template_o" not in report.missing
    # depth 3 source into a depth 2 model: block 2 unexpected; head and cls token unexpected
    assert "blocks.2.attn.qkv.weight" in report.unexpected
    assert "head.weight" in report.unexpected and "cls_token" in report.unexpected
    # our own modules are reported missing
    assert any(k.startswith("mhb.") for k in report.missing)
    assert any(k.startswith("head.") for k in report.missing)
    assert not any(k.startswith("blocks.0.attn.qkv") for k in report.missing)


def test_ostrack_separate_tables_and_same_grid_is_identity():
    model = build_model(MICRO, seed=0)
    sd = _vit_state(cls=False)
    del sd["pos_embed"]
    sd["pos_embed_x"] = torch.randn(1, 16, 32)  # already the 4x4 search grid
    sd["pos_embed_z"] = torch.randn(1, 4, 32)
    load_pretrained_vit(model, sd)
    torch.testing.assert_close(model.pos_search, sd["pos_embed_x"])
    torch.testing.assert_close(model.pos_template, sd["pos_embed_z"])


def test_shape_mismatch_is_reported_not_loaded():
    model = build_model(MICRO, seed=0)
    before = model.blocks[0].attn.qkv.weight.clone()
    report = load_pretrained_vit(model, _vit_state(dim=48))
    torch.testing.assert_close(model.blocks[0].attn.qkv.weight, before)
    assert "blocks.0.attn.qkv.weight" in report.missing
