"""Structured pruning (train/prune.py): the kept units are the heavy ones, a pruned model loads
strictly, and where the dropped units carry nothing the narrow model computes exactly what the wide one did."""

import pytest

torch = pytest.importorskip("torch")

from matrack_rt.config import MATrackConfig  # noqa: E402
from matrack_rt.errors import ConfigError  # noqa: E402
from matrack_rt.model import MATrack, read_checkpoint  # noqa: E402
from matrack_rt.train import train  # noqa: E402
from matrack_rt.train.prune import prune_head, prune_mlp, pruned_config, top_indices  # noqa: E402

from test_train import TINY_MODEL, read_log, tiny_config  # noqa: E402

TINY = MATrackConfig.from_dict({**MATrackConfig("t").to_dict(), **TINY_MODEL, "name": "tiny"})


def tiny_model(seed: int) -> MATrack:
    torch.manual_seed(seed)
    model = MATrack(TINY).eval()
    for m in model.modules():  # non-trivial BatchNorm statistics, so the head check means something
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return model


@pytest.mark.parametrize("score, keep, expected", [
    ([0.1, 3.0, 2.0, 0.5], 2, [1, 2]),
    ([5.0, 0.0, 0.0, 4.0], 2, [0, 3]),
    ([1.0, 2.0, 3.0], 3, [0, 1, 2]),
    ([0.3, 0.1, 0.2], 1, [0]),
])
def test_top_indices_keeps_the_largest_in_index_order(score, keep, expected):
    assert top_indices(torch.tensor(score), keep).tolist() == expected


@pytest.mark.parametrize("hidden", [96, 64, 17])
def test_pruned_mlp_equals_the_wide_one_when_dropped_units_write_nothing(hidden):
    model = tiny_model(hidden)
    wide = model.config.embed_dim * 4  # 128
    drop = torch.randperm(wide)[: wide - hidden]
    for block in model.blocks:
        block.mlp.fc2.weight.data[:, drop] = 0.0  # these units cannot matter
    state = prune_mlp(model.state_dict(), model.config.depth, hidden)
    narrow = MATrack(MATrackConfig.from_dict(pruned_config(model.config.to_dict(), hidden, None))).eval()
    narrow.load_state_dict(state, strict=True)
    kept = sorted(set(range(wide)) - set(drop.tolist()))
    assert torch.equal(state["blocks.0.mlp.fc1.weight"], model.blocks[0].mlp.fc1.weight.data[kept])
    x = torch.randn(2, 7, model.config.embed_dim)
    for a, b in zip(model.blocks, narrow.blocks):
        torch.testing.assert_close(b.mlp(x), a.mlp(x), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("channels", [(8, 8, 4, 4), (12, 4, 8, 2), (16, 8, 8, 8)])
def test_pruned_head_equals_the_wide_one_when_dropped_channels_are_silent(channels):
    model = tiny_model(sum(channels))
    for branch in (model.head.score, model.head.size, model.head.offset):
        for layer, width in enumerate(channels):
            bn = branch[layer][1]
            silent = torch.randperm(bn.num_features)[: bn.num_features - width]
            bn.weight.data[silent] = 0.0  # BN output = beta = 0, ReLU 0: the channel says nothing
            bn.bias.data[silent] = 0.0
    state = prune_head(model.state_dict(), channels)
    narrow = MATrack(MATrackConfig.from_dict(pruned_config(model.config.to_dict(), None, channels))).eval()
    narrow.load_state_dict(state, strict=True)
    feat = torch.randn(1, model.config.embed_dim, model.config.feat_size, model.config.feat_size)
    for a, b in zip(model.head(feat), narrow.head(feat)):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("mlp_hidden, head_channels, match", [
    (0, None, "mlp hidden must be in"),
    (129, None, "mlp hidden must be in"),
    (True, None, "must be an int"),
    (None, (8, 8, 8), "four ints"),
    (None, (8, 8, 8, 9), "head channels must be in"),
    (None, (0, 8, 8, 8), "head channels must be in"),
    (None, (8.0, 8, 8, 8), "four ints"),
])
def test_bad_widths_are_refused_and_nothing_is_written(tmp_path, mlp_hidden, head_channels, match):
    from matrack_rt.train.trainer import compact_checkpoint

    src = tmp_path / "src.pt"
    torch.save({"config": TINY.to_dict(), "state_dict": tiny_model(0).state_dict()}, src)
    with pytest.raises(ConfigError, match=match):
        compact_checkpoint(src, tmp_path / "small.pt", mlp_hidden=mlp_hidden, head_channels=head_channels)
    assert not (tmp_path / "small.pt").exists()


def test_pruned_compact_checkpoint_fine_tunes_with_matching_overrides(tmp_path):
    from matrack_rt.train.trainer import compact_checkpoint

    train(tiny_config(tmp_path / "a", steps=4, ntc={"steps": 0}))
    small = read_checkpoint(compact_checkpoint(tmp_path / "a" / "final.pt", tmp_path / "small.pt",
                                               mlp_hidden=64, head_channels=(8, 8, 4, 4)))
    assert small["config"]["mlp_ratio"] == 2.0 and small["config"]["head_channels"] == [8, 8, 4, 4]
    assert small["state_dict"]["blocks.1.mlp.fc2.weight"].shape == (32, 64)
    over = {**TINY_MODEL, "mlp_ratio": 2.0, "head_channels": [8, 8, 4, 4]}
    train(tiny_config(tmp_path / "b", steps=6, ntc={"steps": 0}, model_overrides=over,
                      resume_from=str(tmp_path / "small.pt")))
    assert [r["step"] for r in read_log(tmp_path / "b")] == [5, 6]


@pytest.mark.parametrize("argv, message", [
    (["--mlp-hidden", "64"], "go with --compact"),
    (["--compact", "a.pt", "b.pt", "--head-channels", "8,8"], "four comma-separated ints"),
    (["--compact", "a.pt", "b.pt", "--head-channels", "8,x,8,8"], "four comma-separated ints"),
])
def test_command_line_refuses_bad_shaping_options(argv, message, capsys):
    from matrack_rt.train.__main__ import main

    with pytest.raises(SystemExit):
        main(argv)
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("search_size, search_factor, min_side", [
    (48, 3.0, 6),       # smaller crop, same frame scale: 64 px at 4 -> 48 px at 3
    (48, None, 8),      # smaller crop, same field
    (None, 5.0, 10),    # the same crop, more context
])
def test_compact_checkpoint_moves_to_another_search_crop(tmp_path, search_size, search_factor, min_side):
    from matrack_rt.train.trainer import compact_checkpoint

    src = tmp_path / "src.pt"
    cfg = TINY.replace(search_min_side=8)
    torch.manual_seed(0)
    model = MATrack(cfg)
    torch.save({"config": cfg.to_dict(), "state_dict": model.state_dict()}, src)
    out = read_checkpoint(compact_checkpoint(src, tmp_path / "s.pt", search_size=search_size,
                                             search_factor=search_factor))
    new = MATrackConfig.from_dict(out["config"])
    assert new.search_size == (search_size or 64) and new.search_factor == (search_factor or 4.0)
    assert new.search_min_side == min_side  # the floor binds below the same target side
    m = MATrack(new)
    m.load_state_dict({k: v.float() for k, v in out["state_dict"].items()})  # strict: every weight fits
    for key, value in model.state_dict().items():
        if not key.startswith("pos_search"):
            torch.testing.assert_close(out["state_dict"][key].float(), value.half().float())  # kept as it was
    assert out["state_dict"]["pos_search"].shape[1] == new.layout.search


def test_compact_checkpoint_refuses_a_bad_search_size(tmp_path):
    from matrack_rt.train.trainer import compact_checkpoint

    src = tmp_path / "src.pt"
    torch.save({"config": TINY.to_dict(), "state_dict": tiny_model(0).state_dict()}, src)
    with pytest.raises(ConfigError, match="search_size must be"):
        compact_checkpoint(src, tmp_path / "s.pt", search_size=50)
    assert not (tmp_path / "s.pt").exists()


def test_a_checkpoint_moved_to_a_smaller_search_crop_fine_tunes(tmp_path):
    """48 px at factor 3: a 3 x 3 score map (odd, the target's cell on the centre) trains and resumes."""
    from matrack_rt.train.trainer import compact_checkpoint

    train(tiny_config(tmp_path / "a", steps=4, ntc={"steps": 0}))
    compact_checkpoint(tmp_path / "a" / "final.pt", tmp_path / "s48.pt", search_size=48, search_factor=3.0)
    over = {**TINY_MODEL, "search_size": 48, "search_factor": 3.0}
    train(tiny_config(tmp_path / "b", steps=6, ntc={"steps": 2}, model_overrides=over,
                      resume_from=str(tmp_path / "s48.pt")))
    assert [r["step"] for r in read_log(tmp_path / "b") if "step" in r][:2] == [5, 6]
    assert MATrackConfig.from_dict(read_checkpoint(tmp_path / "b" / "final.pt")["config"]).feat_size == 3
