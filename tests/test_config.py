import pytest

from matrack_rt.config import CONFIGS, MATrackConfig, get_config
from matrack_rt.errors import ConfigError, MATrackError


@pytest.mark.parametrize(
    "name, tokens, feat",
    [("base", 707, 16), ("small", 707, 16), ("tiny", 707, 16), ("edge", 163, 8)],
)
def test_token_layout(name, tokens, feat):
    cfg = get_config(name)
    assert cfg.layout.total == tokens
    assert cfg.feat_size == feat
    assert cfg.output_stride == 16


def test_base_group_sizes_match_the_paper():
    lay = get_config("base").layout
    assert lay.sizes == (256, 225, 64, 64, 49, 49)
    assert lay.span("z_d") == (545, 609)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"search_size": 250}, "multiple of 16"),
        ({"template_size": 16}, ">= 32"),
        ({"embed_dim": 100, "num_heads": 3}, "divisible"),
        ({"update_low": 0.9, "update_high": 0.5}, "update band"),
        ({"search_factor": 0}, "positive"),
        ({"head_channels": (8, 8, 8)}, "4 positive"),
        ({"depth": 0}, "positive int"),
        ({"search_min_side": -1}, "search_min_side"),
        ({"search_min_side": 64.5}, "search_min_side"),
        ({"search_min_side": True}, "search_min_side"),
        ({"template_min_side": -1}, "template_min_side"),
        ({"template_min_side": 24.0}, "template_min_side"),
        ({"template_attention": "asymmetric"}, r"template_attention must be one of \('joint', 'self'\)"),
    ],
)
def test_invalid_configs_raise(changes, message):
    with pytest.raises(ConfigError, match=message) as info:
        CONFIGS["edge"].replace(**changes)
    assert isinstance(info.value, (MATrackError, ValueError))


def test_roundtrip_and_unknown_keys():
    cfg = CONFIGS["edge"]
    assert MATrackConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown config keys"):
        MATrackConfig.from_dict({**cfg.to_dict(), "depht": 3})
    with pytest.raises(ConfigError, match="unknown configuration"):
        get_config("huge")


@pytest.mark.parametrize(
    "attention, depth, rows",
    [("joint", 2, 50), ("joint", 4, 50), ("self", 2, 316), ("self", 1, 216), ("self", 4, 516)],
)
def test_template_token_rows(attention, depth, rows):
    """joint: the 50 fused template tokens of edge; self: alignment k, v (2 x 50), per block k, v
    (2 x 50) and z_d (16)."""
    assert CONFIGS["edge"].replace(template_attention=attention, depth=depth).template_token_rows == rows


def test_joint_attention_is_left_out_of_the_dict_and_self_roundtrips():
    """Configs (and so model ids) from before template_attention existed stay the same."""
    assert "template_attention" not in CONFIGS["edge"].to_dict()
    cached = CONFIGS["edge"].replace(template_attention="self")
    assert cached.to_dict()["template_attention"] == "self"
    assert MATrackConfig.from_dict(cached.to_dict()) == cached
