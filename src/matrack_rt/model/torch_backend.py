"""The reference model behind the runtime's ``Backend`` interface, so the same ``Tracker`` logic
runs on torch and on onnxruntime (end-to-end parity). Torch side only: the runtime never imports it."""

from __future__ import annotations

import numpy as np
import torch

from ..session import ModelMetadata
from .export import metadata_for, model_id
from .matrack import MATrack


class TorchBackend:
    def __init__(self, model: MATrack) -> None:
        self.net = model.eval()
        self.metadata = ModelMetadata.from_props(metadata_for(model, "backbone_head", model_id(model)), "torch model")

    @torch.no_grad()
    def run_graph1(self, template_tokens, search) -> dict[str, np.ndarray]:
        out = self.net.predict_tokens(torch.from_numpy(template_tokens), torch.from_numpy(search))
        return {k: v.numpy() for k, v in out.items()}

    @torch.no_grad()
    def run_ntc(self, search_tokens, dynamic_tokens, template_static, template_dynamic) -> tuple[float, np.ndarray]:
        conf = self.net.confidence(torch.from_numpy(search_tokens), torch.from_numpy(dynamic_tokens))
        tokens = self.net.encode_templates(torch.from_numpy(template_static), torch.from_numpy(template_dynamic))
        return float(conf[0, 0]), tokens.numpy()
