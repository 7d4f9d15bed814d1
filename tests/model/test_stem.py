"""The ImageNet MobileNetV2 stem: same token grid as the patch conv, torchvision key layout,
frozen BatchNorm, sha256-checked loading."""

import pytest

torch = pytest.importorskip("torch")

from matrack_rt.config import CONFIGS  # noqa: E402
from matrack_rt.errors import ConfigError, WeightsError  # noqa: E402
from matrack_rt.model import build_model  # noqa: E402
from matrack_rt.model.stem import MobileNetV2Stem, OverlappedPatchEmbed, overlapped_conv_tokens  # noqa: E402
from matrack_rt.weights import PretrainedWeights, sha256_of  # noqa: E402


@pytest.mark.parametrize("size, ordinary, overlapped", [(64, 16, 9), (128, 64, 49), (256, 256, 225)])
def test_stem_grid_matches_the_patch_conv(size, ordinary, overlapped):
    img = torch.randn(2, 3, size, size)
    for stem in (MobileNetV2Stem(24), OverlappedPatchEmbed(24)):
        x, xo = stem.eval()(img)
        assert x.shape == (2, ordinary, 24) and xo.shape == (2, overlapped, 24)


@pytest.mark.parametrize("c_in, kernel, stride, size", [(32, 2, 1, 16), (32, 2, 1, 8), (3, 16, 8, 128), (3, 16, 8, 64)])
def test_strided_token_convs_equal_the_full_grid_split(c_in, kernel, stride, size):
    """Two stride-2s convs give exactly the even and odd cells of the full stride-s grid."""
    conv = torch.nn.Conv2d(c_in, 24, kernel, stride)
    x = torch.randn(2, c_in, size, size)
    full = conv(x)
    ordinary, overlapped = overlapped_conv_tokens(x, conv)
    torch.testing.assert_close(ordinary, full[:, :, 0::2, 0::2].flatten(2).transpose(1, 2), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(overlapped, full[:, :, 1::2, 1::2].flatten(2).transpose(1, 2), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("conv", [torch.nn.Conv2d(3, 8, 2, 1, padding=1), torch.nn.Conv2d(4, 8, 2, 1, groups=2),
                                  torch.nn.Conv2d(3, 8, 2, (1, 2))])
def test_strided_token_convs_refuse_convs_they_would_get_wrong(conv):
    with pytest.raises(ValueError, match="unpadded"):
        overlapped_conv_tokens(torch.randn(1, conv.in_channels, 16, 16), conv)


def test_edge_uses_the_pretrained_stem_and_keeps_the_token_layout():
    assert CONFIGS["edge"].stem == "mobilenet_v2" and CONFIGS["base"].stem == "patch"
    assert CONFIGS["edge"].layout.total == CONFIGS["edge_patch"].layout.total == 163
    with pytest.raises(ConfigError, match="stem"):
        CONFIGS["edge"].replace(stem="resnet50")


def test_stem_batchnorm_stays_frozen_in_training():
    model = build_model("edge", seed=0).train()
    bn = [m for m in model.patch_embed.body.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bn and not any(m.training for m in bn)
    before = [m.running_mean.clone() for m in bn]
    model.predict(**model.example_inputs(batch=2, generator=torch.Generator().manual_seed(1)))
    assert all(torch.equal(a, m.running_mean) for a, m in zip(before, bn))
    assert model.head.training  # the rest trains normally


def torchvision_like_state(stem: MobileNetV2Stem) -> dict:
    """What torchvision's MobileNetV2 state_dict holds: features.* (all 19 blocks) + classifier."""
    gen = torch.Generator().manual_seed(5)
    state = {f"features.{k}": torch.randn(v.shape, generator=gen) if v.is_floating_point() else v
             for k, v in stem.body.state_dict().items()}
    state["features.7.conv.0.0.weight"] = torch.randn(192, 32, 1, 1)  # beyond stride 8: ignored
    state["classifier.1.weight"] = torch.randn(1000, 1280)
    return state


@pytest.fixture
def fake_weights(tmp_path, monkeypatch):
    """A torchvision-layout file registered (by its own sha256) as the mobilenet_v2 weights."""
    stem = MobileNetV2Stem(8)
    state = torchvision_like_state(stem)
    path = tmp_path / "mobilenet_v2-fake.pth"
    torch.save(state, path)
    spec = PretrainedWeights("mobilenet_v2", "pkg==0", f"pkg/{path.name}", sha256_of(path), "fake")
    monkeypatch.setitem(__import__("matrack_rt.weights").weights.WEIGHTS, "mobilenet_v2", spec)
    return path, state


def test_load_imagenet_copies_the_stride8_blocks(fake_weights):
    path, state = fake_weights
    stem = MobileNetV2Stem(8)
    assert stem.load_imagenet(path) == len(stem.body.state_dict())
    for k, v in stem.body.state_dict().items():
        assert torch.equal(v, state[f"features.{k}"]), k


def test_load_imagenet_rejects_a_wrong_file(fake_weights, tmp_path):
    path, state = fake_weights
    other = tmp_path / "other.pth"
    torch.save({k: v + 1 if v.is_floating_point() else v for k, v in state.items()}, other)
    stem = MobileNetV2Stem(8)
    ref = {k: v.clone() for k, v in stem.state_dict().items()}
    with pytest.raises(WeightsError, match="sha256"):
        stem.load_imagenet(other)
    with pytest.raises(WeightsError, match="not found"):
        stem.load_imagenet(tmp_path / "missing.pth")
    assert all(torch.equal(ref[k], v) for k, v in stem.state_dict().items())  # untouched


def test_load_torchvision_state_is_strict_about_keys(fake_weights):
    _, state = fake_weights
    stem = MobileNetV2Stem(8)
    broken = dict(state)
    del broken["features.3.conv.1.0.weight"]
    with pytest.raises(WeightsError, match="missing"):
        stem.load_torchvision_state(broken)
    with pytest.raises(WeightsError, match="state_dict"):
        stem.load_torchvision_state([1, 2])
