"""The same Tracker logic on onnxruntime and on the torch reference model: same boxes, same updates."""

import numpy as np
import pytest

pytest.importorskip("torch")

from matrack_rt import OnnxModel, Tracker  # noqa: E402
from matrack_rt.model.torch_backend import TorchBackend  # noqa: E402
from matrack_rt.synth import SceneConfig, make_sequence  # noqa: E402


@pytest.mark.parametrize("fixture", ["micro_export", "micro_self_export", "edge_export"])
def test_tracker_parity_over_a_synthetic_sequence(fixture, request):
    model, g1 = request.getfixturevalue(fixture)
    seq = make_sequence(1_000_500, 110, SceneConfig(width=240, height=180, backgrounds="procedural"))
    # every frame is an update candidate and the band admits all, so updates follow s_c exactly
    opts = dict(min_update_interval=3, update_band=(0.5, 1.0) if fixture == "edge_export" else (0.0, 1.0),
                lost_threshold=0.0)
    ort_t = Tracker(OnnxModel(g1, providers=["CPUExecutionProvider"]), **opts)
    torch_t = Tracker(TorchBackend(model), **opts)
    for t in (ort_t, torch_t):
        t.init(seq.frames[0], seq.boxes[0])
    moved = 0
    for i, f in enumerate(seq.frames[1:], 1):
        a, b = ort_t.track(f), torch_t.track(f)
        np.testing.assert_allclose(a.box, b.box, atol=0.01, err_msg=f"frame {i}")
        assert a.template_updated == b.template_updated, f"frame {i}"
        moved += a.box != tuple(seq.boxes[0])
    assert moved > 50  # the boxes really changed over the sequence
