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
