"""MultiTracker: each target as a lone Tracker on the same graphs, one batched call per frame, and bad input that
leaves every target as it was."""

import numpy as np
import pytest

from matrack_rt import (
    ConfigError, InvalidBoxError, InvalidFrameError, MultiTracker, NotInitializedError, OnnxModel, Tracker,
    UnknownTargetError,
)
from matrack_rt.synth import EVAL_SEED_BASE, SceneConfig, make_sequence


@pytest.fixture(scope="module")
def clip():
    seq = make_sequence(EVAL_SEED_BASE + 5, 40, SceneConfig(width=320, height=240, backgrounds="procedural"))
    return seq.frames, seq.boxes


def _boxes(first_box):
    """The scene's target and three more places of its size."""
    x, y, w, h = first_box
    return [np.array(first_box), np.array([20.0, 30.0, w, h]), np.array([200.0, 40.0, w, h]),
            np.array([150.0, 170.0, w + 6, h + 4])]


class CountingModel:
    """An OnnxModel that counts graph calls and the batch each got."""

    def __init__(self, inner):
        self.inner, self.metadata, self.graph1_batches, self.graph2_batches = inner, inner.metadata, [], []

    def run_graph1(self, tokens, search):
        self.graph1_batches.append(len(search))
        return self.inner.run_graph1(tokens, search)

    def run_ntc(self, *args):
        self.graph2_batches.append(1)
        return self.inner.run_ntc(*args)

    def run_ntc_batch(self, *args):
        self.graph2_batches.append(len(args[0]))
        return self.inner.run_ntc_batch(*args)


@pytest.mark.parametrize("n", [1, 3, 4])
def test_each_target_is_tracked_as_a_lone_tracker_would_track_it(micro_batch_export, clip, n):
    frames, truth = clip
    model = OnnxModel(micro_batch_export[1], intra_op_threads=1)
    boxes = _boxes(truth[0])[:n]
    options = {"lost_threshold": 0.0, "update_band": (0.0, 1.0), "min_update_interval": 3}  # updates at every check
    lone = [Tracker(model, **options) for _ in boxes]
    for t, b in zip(lone, boxes):
        t.init(frames[0], b)
    counting = CountingModel(model)
    multi = MultiTracker(counting, **options)
    ids = [multi.add(frames[0], b) for b in boxes]
    assert ids == list(range(1, n + 1)) and multi.targets == tuple(ids)
    updates = 0
    for f in frames[1:]:
        alone = [t.track(f) for t in lone]
        together = multi.track(f)
        assert list(together) == ids
        for i, r in zip(ids, alone):
            np.testing.assert_allclose(together[i].box, r.box, atol=0.05)
            assert (together[i].ok, together[i].template_updated) == (r.ok, r.template_updated)
            updates += r.template_updated
    assert counting.graph1_batches == [n] * (len(frames) - 1)  # one graph-1 call a frame, all targets in it
    assert counting.graph2_batches and set(counting.graph2_batches) <= set(range(1, n + 1))
    assert updates > 0  # the NTC path ran, batched


def test_int8_batches_share_a_quantization_scale_but_track_the_same_target(micro_batch_export, clip):
    """Dynamic int8 quantizes the whole batch with one scale: boxes differ from a lone tracker's a little."""
    frames, truth = clip
    int8 = OnnxModel(str(micro_batch_export[1]).replace(".onnx", ".int8.onnx"), intra_op_threads=1)
    lone = Tracker(int8, lost_threshold=0.0)
    lone.init(frames[0], truth[0])
    multi = MultiTracker(int8, lost_threshold=0.0)
    for b in _boxes(truth[0]):
        multi.add(frames[0], b)
    for f in frames[1:]:
        r, m = lone.track(f), multi.track(f)[1]
    assert np.abs(np.array(r.box) - np.array(m.box)).max() < 0.5 * max(truth[0][2:])


def test_a_removed_target_leaves_the_others_as_they_were(micro_batch_export, clip):
    frames, truth = clip
    model = OnnxModel(micro_batch_export[1], intra_op_threads=1)
    boxes = _boxes(truth[0])
    multi, reference = MultiTracker(model, lost_threshold=0.0), MultiTracker(model, lost_threshold=0.0)
    a, b, c = (multi.add(frames[0], x) for x in boxes[:3])
    ra, rc = reference.add(frames[0], boxes[0]), reference.add(frames[0], boxes[2])
    multi.track(frames[1]), reference.track(frames[1])
    multi.remove(b)
    assert multi.targets == (a, c)
    for f in frames[2:12]:
        got, want = multi.track(f), reference.track(f)
        np.testing.assert_allclose(got[a].box, want[ra].box, atol=1e-9)
        np.testing.assert_allclose(got[c].box, want[rc].box, atol=1e-9)
    d = multi.add(frames[12], boxes[1])
    assert d == 4 and multi.targets == (a, c, d)  # ids are never reused
    assert set(multi.track(frames[13])) == {a, c, d}


def _state(multi):
    return {i: (t._state.box.copy(), t._state.frame_index, t._state.template_tokens) for i, t in multi._trackers.items()}


@pytest.mark.parametrize("bad, error, message", [
    (lambda m, f: m.add(f, (5000, 10, 20, 20)), InvalidBoxError, "outside"),
    (lambda m, f: m.add(f, (10, 10, 0, 20)), InvalidBoxError, "must be > 0"),
    (lambda m, f: m.add(f[:100], (10, 10, 20, 20)), InvalidFrameError, "were added on"),
    (lambda m, f: m.remove(99), UnknownTargetError, "no target 99"),
    (lambda m, f: m.track(f[:100]), InvalidFrameError, "frame size changed"),
    (lambda m, f: m.track(f.astype(np.float32)), TypeError, "uint8"),
])
def test_bad_input_is_refused_and_every_target_goes_on(micro_batch_export, clip, bad, error, message):
    frames, truth = clip
    multi = MultiTracker(OnnxModel(micro_batch_export[1], intra_op_threads=1), lost_threshold=0.0)
    for b in _boxes(truth[0])[:2]:
        multi.add(frames[0], b)
    multi.track(frames[1])
    before = _state(multi)
    with pytest.raises(error, match=message):
        bad(multi, frames[2])
    after = _state(multi)
    assert after.keys() == before.keys()
    for i in before:
        np.testing.assert_array_equal(after[i][0], before[i][0])
        assert after[i][1:] == before[i][1:] or after[i][2] is before[i][2]
    assert set(multi.track(frames[2])) == set(before)  # and it tracks on


def test_tracking_with_no_targets_and_a_fixed_batch_model_are_refused(micro_batch_export, micro_export):
    multi = MultiTracker(OnnxModel(micro_batch_export[1], intra_op_threads=1))
    with pytest.raises(NotInitializedError, match="no targets"):
        multi.track(np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(ConfigError, match="batch axis"):
        MultiTracker(OnnxModel(micro_export[1], intra_op_threads=1))
    with pytest.raises(ConfigError, match="lost_threshold"):
        MultiTracker(OnnxModel(micro_batch_export[1], intra_op_threads=1), lost_threshold=2.0)


def test_the_shipped_batch_files_load_with_the_shipped_settings():
    multi = MultiTracker()
    meta = multi.model.metadata
    assert meta.batch == "dynamic" and meta.precision == "int8-dynamic"
    assert (meta.model_id, meta.lost_threshold, meta.motion_lead) == (Tracker().model.metadata.model_id, 0.1, 0.5)


def test_default_trackers_share_one_loaded_model():
    assert Tracker().model is Tracker().model
    assert Tracker(intra_op_threads=1).model is not Tracker().model  # an explicit choice loads its own
