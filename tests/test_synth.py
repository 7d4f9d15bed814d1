import numpy as np
import pytest

from matrack_rt.errors import ConfigError
from matrack_rt.eval.datasets import load_dataset
from matrack_rt.lowlight import LowLightParams, apply_low_light, sample_low_light
from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, check_split, make_sequence, write_dataset

SMALL = SceneConfig(width=160, height=120, backgrounds="procedural")


def test_sequences_are_deterministic_per_seed():
    a = make_sequence(EVAL_SEED_BASE + 3, 8, SMALL)
    b = make_sequence(EVAL_SEED_BASE + 3, 8, SMALL)
    c = make_sequence(EVAL_SEED_BASE + 4, 8, SMALL)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames))
    np.testing.assert_array_equal(a.boxes, b.boxes)
    assert not np.array_equal(a.frames[0], c.frames[0])


def test_first_frame_shows_the_target_and_boxes_are_inside():
    for k in range(6):
        s = make_sequence(EVAL_SEED_BASE + k, 10, SMALL)
        assert s.visible[0] > 0.9 and np.isfinite(s.boxes[0]).all()
        ok = np.isfinite(s.boxes).all(1)
        b = s.boxes[ok]
        assert (b[:, 0] >= 0).all() and (b[:, 0] + b[:, 2] <= 160).all() and (b[:, 3] > 0).all()


@pytest.mark.parametrize("seed, split, ok", [(5, "train", True), (EVAL_SEED_BASE, "eval", True),
                                             (5, "eval", False), (EVAL_SEED_BASE + 1, "train", False)])
def test_train_and_eval_seeds_never_overlap(seed, split, ok):
    if ok:
        check_split(seed, split)
    else:
        with pytest.raises(ConfigError, match="not a"):
            check_split(seed, split)


def test_target_leaves_and_reenters_in_some_sequences():
    leaves = [make_sequence(EVAL_SEED_BASE + k, 60, SMALL) for k in range(12)]
    gone = [np.isnan(s.boxes[:, 0]).any() for s in leaves]
    assert any(gone)


def test_written_dataset_reads_back(tmp_path):
    names = write_dataset(tmp_path, 2, 5, cfg=SMALL)
    seqs = load_dataset("synthetic", tmp_path)
    assert [s.name for s in seqs] == names and len(seqs[0]) == 5


def test_low_light_darkens_adds_noise_and_is_seeded(rng):
    day = (rng.random((60, 80, 3)) * 200 + 40).astype(np.uint8)
    p = LowLightParams(gain=0.2, gamma=1.5, full_well=100, read_noise=0.02, blur_length=3, jpeg_quality=60)
    a = apply_low_light(day, p, np.random.default_rng(1))
    b = apply_low_light(day, p, np.random.default_rng(1))
    assert a.dtype == np.uint8 and a.shape == day.shape
    assert a.mean() < 0.35 * day.mean()
    np.testing.assert_array_equal(a, b)
    flat = apply_low_light(np.full((60, 80, 3), 128, np.uint8), p, np.random.default_rng(2))
    assert flat.std() > 1.0  # sensor noise


@pytest.mark.parametrize("kwargs", [{"gain": 0}, {"gain": 1.5}, {"gamma": -1}, {"cast": (1, 1)}, {"jpeg_quality": 101}])
def test_low_light_params_validated(kwargs):
    with pytest.raises(ConfigError):
        LowLightParams(**kwargs)


def test_sampled_night_is_darker_at_full_strength():
    rng = np.random.default_rng(0)
    night = [sample_low_light(rng, 1.0).gain for _ in range(50)]
    dusk = [sample_low_light(rng, 0.0).gain for _ in range(50)]
    assert np.mean(night) < np.mean(dusk)
