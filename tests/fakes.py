"""A scripted backend for tracker tests: maps are crafted, no network runs."""

from __future__ import annotations

import json

import numpy as np

from matrack_rt.config import MATrackConfig
from matrack_rt.session import ModelMetadata


def fake_metadata(search=64, template=32, feat=4, low=0.5, high=1.0) -> ModelMetadata:
    # a configuration only for the token shapes of graph 2's placeholder inputs at init
    config = MATrackConfig("fake", search_size=search, template_size=template, embed_dim=8, depth=1, num_heads=1,
                           mhb_heads=1, aktg_hidden=4, head_channels=(4, 4, 4, 4), ntc_dim=4)
    return ModelMetadata(
        role="backbone_head", model_id="fake", config_name="fake", search_size=search,
        template_size=template, search_factor=4.0, template_factor=2.0, output_stride=search // feat,
        feat_size=feat, update_low=low, update_high=high, precision="fp32", exporter_version="test",
        lost_threshold=None, props={"matrack_rt.config": json.dumps(config.to_dict())},
    )


class ScriptedBackend:
    """Each call to run_graph1 pops the next (score, cell, size, confidence) from a script:
    a peak of ``score`` at ``cell`` (iy, ix) with box size ``size`` (crop-normalized w, h)."""

    def __init__(self, script, feat=4):
        self.metadata = fake_metadata(feat=feat)
        self.script = list(script)
        self.calls = 0
        self.ntc_calls = 0
        self.candidates = []  # the dynamic-template crops graph 2 was given
        self.feat = feat
        self._conf = 0.9

    def run_graph1(self, template_tokens, search):
        assert template_tokens.shape == (1, 2, 3) and search.shape == (1, 64, 64, 3)
        self.last_tokens = template_tokens
        score, cell, size, conf = self.script[min(self.calls, len(self.script) - 1)]
        self.calls += 1
        f = self.feat
        s = np.full((1, 1, f, f), 0.01, np.float32)
        s[0, 0][cell] = score
        sz = np.zeros((1, 2, f, f), np.float32)
        sz[0, :, cell[0], cell[1]] = size
        off = np.full((1, 2, f, f), 0.5, np.float32)
        self._conf = conf
        return {"score_map": s, "size_map": sz, "offset_map": off,
                "search_tokens": np.zeros((1, 4, 8), np.float32), "dynamic_tokens": np.zeros((1, 1, 8), np.float32)}

    def run_ntc(self, search_tokens, dynamic_tokens, template_static, template_dynamic):
        self.ntc_calls += 1
        self.candidates.append(template_dynamic)
        return self._conf, self.encode(template_static, template_dynamic)

    @staticmethod
    def encode(template_static, template_dynamic):
        """Tokens that tell the two crops apart: per-channel means of each."""
        assert template_static.shape == template_dynamic.shape == (1, 32, 32, 3)
        means = [c.reshape(-1, 3).mean(axis=0) for c in (template_static, template_dynamic)]
        return np.stack(means)[None].astype(np.float32)
