"""Shared fixtures. Torch-needing fixtures skip cleanly when torch is not installed."""

from __future__ import annotations

import numpy as np
import pytest

from matrack_rt.config import MATrackConfig

# A tiny configuration for fast tests: 35 tokens (search 64 -> 4x4 + 3x3, templates 32 -> 2x2 + 1x1).
MICRO = MATrackConfig(
    "micro", search_size=64, template_size=32, embed_dim=32, depth=2, num_heads=2, mhb_heads=2,
    aktg_hidden=8, head_channels=(16, 8, 8, 8), ntc_dim=16,
)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng()


def well_conditioned(model):
    """A random model that behaves like a tracker numerically: random-init score maps saturate
    (ties at 1.0) and boxes collapse to the clip margin, which turns float noise into chaos over
    100 frames. Shrink the score logits (unique peak) and pin size ~ 1/4 of the crop (the target's
    size at factor 4) and offsets ~ the cell centre."""
    import math

    import torch

    with torch.no_grad():
        model.head.score[-1].weight.mul_(0.05)
        for branch, bias in ((model.head.size, math.log(0.25 / 0.75)), (model.head.offset, 0.5)):
            branch[-1].weight.mul_(0.05)
            branch[-1].bias.fill_(bias)
    return model


@pytest.fixture(scope="session")
def micro_export(tmp_path_factory):
    """(model, graph-1 path) of a seeded random micro model exported to ONNX."""
    pytest.importorskip("torch")
    from matrack_rt.model import build_model
    from matrack_rt.model.export import export_graphs

    model = well_conditioned(build_model(MICRO, seed=3).eval())
    g1, _ = export_graphs(model, tmp_path_factory.mktemp("micro") / "micro.onnx")
    return model, g1


@pytest.fixture(scope="session")
def shipped_fp32():
    """(None, graph-1 path) of the fp32 pair the package ships (``Tracker()`` loads its int8 variant;
    the other engines load this one)."""
    from matrack_rt import default_model_path
    from matrack_rt.graph_io import fp32_graph_of

    return None, fp32_graph_of(default_model_path())


@pytest.fixture(scope="session")
def micro_self_export(tmp_path_factory):
    """The same for the template_attention = "self" micro model (graph 2 caches the template stream)."""
    pytest.importorskip("torch")
    from matrack_rt.model import build_model
    from matrack_rt.model.export import export_graphs

    model = well_conditioned(build_model(MICRO.replace(template_attention="self"), seed=3).eval())
    g1, _ = export_graphs(model, tmp_path_factory.mktemp("micro_self") / "micro_self.onnx")
    return model, g1


@pytest.fixture(scope="session")
def edge_export(tmp_path_factory):
    pytest.importorskip("torch")
    from matrack_rt.model import build_model
    from matrack_rt.model.export import export_graphs

    model = well_conditioned(build_model("edge", seed=11).eval())
    g1, _ = export_graphs(model, tmp_path_factory.mktemp("edge") / "edge.onnx")
    return model, g1


@pytest.fixture(scope="session")
def micro_batch_export(tmp_path_factory):
    """The micro model of ``micro_export`` exported with a batch axis (MultiTracker's graphs), and its int8 variant."""
    pytest.importorskip("torch")
    import subprocess
    import sys
    from pathlib import Path

    from matrack_rt.model import build_model
    from matrack_rt.model.export import export_graphs

    model = well_conditioned(build_model(MICRO, seed=3).eval())
    g1, _ = export_graphs(model, tmp_path_factory.mktemp("micro_batch") / "micro_batch.onnx", batch="dynamic")
    quantize = Path(__file__).resolve().parents[1] / "export" / "quantize.py"
    subprocess.run([sys.executable, str(quantize), str(g1), "--int8-dynamic"], check=True, capture_output=True)
    return model, g1
