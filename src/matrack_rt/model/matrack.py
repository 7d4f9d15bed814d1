"""The MATrack reference model: preprocessing, overlapped patch embedding, MHB, O-ViT blocks with
AKTG, center head and NTC. Names of forward's arguments and of its outputs are the ONNX names."""

from __future__ import annotations

import torch
from torch import nn

from ..config import MATrackConfig
from ..graph_io import GRAPH1_INPUTS, GRAPH1_OUTPUTS, GRAPH2_OUTPUTS
from .layers import (
    CenterHead,
    MultiscaleHierarchyBlender,
    NighttimeTemplateCalibrator,
    OViTBlock,
    trunc_normal_init,
)
from .stem import OverlappedPatchEmbed, build_stem  # noqa: F401  (OverlappedPatchEmbed: public name)


class MATrack(nn.Module):
    """MATrack (paper Sec. III) for one configuration.

    Inputs are crops as the runtime makes them: uint8 (or float 0..255), shape (B, H, W, 3), BGR
    channel order (OpenCV). Colour conversion and ImageNet normalization happen inside the model,
    so the exported graph takes cv2.warpAffine's output as it is.
    """

    def __init__(self, config: MATrackConfig) -> None:
        super().__init__()
        self.config = config
        c, lay = config.embed_dim, config.layout
        self.patch_embed = build_stem(config.stem, c, config.patch_size, config.patch_stride)
        # Separate learnable positional tables per group; static and dynamic templates share the
        # template tables (as OSTrack shares one template table).
        self.pos_search = nn.Parameter(torch.zeros(1, lay.search, c))
        self.pos_search_o = nn.Parameter(torch.zeros(1, lay.search_o, c))
        self.pos_template = nn.Parameter(torch.zeros(1, lay.template, c))
        self.pos_template_o = nn.Parameter(torch.zeros(1, lay.template_o, c))
        self.mhb = MultiscaleHierarchyBlender(c, config.mhb_heads)
        self.blocks = nn.ModuleList(
            OViTBlock(c, config.num_heads, config.mlp_ratio, config.aktg_hidden, config.gumbel_tau)
            for _ in range(config.depth)
        )
        self.norm = nn.LayerNorm(c)
        self.head = CenterHead(c, config.head_channels)
        self.ntc = NighttimeTemplateCalibrator(c, config.ntc_dim)
        # BGR -> RGB, /255, ImageNet normalization folded into one scale and shift per channel.
        mean, std = torch.tensor(config.mean), torch.tensor(config.std)
        self.register_buffer("pixel_scale", (1.0 / (255.0 * std)).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_shift", (-mean / std).view(1, 3, 1, 1), persistent=False)
        self._groups = self._attention_groups()
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.apply(trunc_normal_init)
        for p in (self.pos_search, self.pos_search_o, self.pos_template, self.pos_template_o):
            nn.init.trunc_normal_(p, std=0.02)
        # Score prior: start the centre map near 0.01 (as detection heads do) so early CE is stable.
        nn.init.constant_(self.head.score[-1].bias, -4.6)

    def _attention_groups(self):
        """Even blocks: {x, z_s, z_d} | {x_o, z_so, z_do}; odd: {x, z_so, z_do} | {x_o, z_s, z_d}."""
        lay = self.config.layout
        x, xo = lay.span("x"), lay.span("x_o")
        z = (lay.span("z_s")[0], lay.span("z_d")[1])  # z_s and z_d are adjacent
        zo = (lay.span("z_so")[0], lay.span("z_do")[1])
        even = ((x, z), (xo, zo))
        odd = ((x, zo), (xo, z))
        return even, odd

    # --- pieces --------------------------------------------------------------------------------
    def preprocess(self, img: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) BGR 0..255 -> (B, 3, H, W) normalized RGB."""
        img = img.to(self.pixel_scale.dtype).permute(0, 3, 1, 2)
        img = img[:, [2, 1, 0]]
        return img * self.pixel_scale + self.pixel_shift

    def forward_features(self, template_static, template_dynamic, search) -> torch.Tensor:
        """Backbone: tokens (B, N, C) in the order [x, x_o, z_s, z_d, z_so, z_do], final-normed."""
        x, x_o = self.patch_embed(self.preprocess(search))
        z_s, z_so = self.patch_embed(self.preprocess(template_static))
        z_d, z_do = self.patch_embed(self.preprocess(template_dynamic))
        tokens = self.mhb(
            x + self.pos_search, x_o + self.pos_search_o,
            z_s + self.pos_template, z_d + self.pos_template,
            z_so + self.pos_template_o, z_do + self.pos_template_o,
        )
        even, odd = self._groups
        for i, block in enumerate(self.blocks):
            tokens = block(tokens, even if i % 2 == 0 else odd)
        return self.norm(tokens)

    def forward_head(self, tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        lay, fs = self.config.layout, self.config.feat_size
        search_tokens = tokens[:, : lay.search]
        a, b = lay.span("z_d")
        dynamic_tokens = tokens[:, a:b]
        feat = search_tokens.transpose(1, 2).reshape(tokens.shape[0], -1, fs, fs)
        score_logits, size_map, offset_map = self.head(feat)
        return {
            "score_logits": score_logits,
            "score_map": torch.sigmoid(score_logits),
            "size_map": size_map,
            "offset_map": offset_map,
            "search_tokens": search_tokens,
            "dynamic_tokens": dynamic_tokens,
        }

    def predict(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        """Graph-1 outputs plus the score logits the training loss needs."""
        return self.forward_head(self.forward_features(template_static, template_dynamic, search))

    def confidence(self, search_tokens: torch.Tensor, dynamic_tokens: torch.Tensor) -> torch.Tensor:
        """Graph 2: NTC update confidence s_c in (0, 1), shape (B, 1)."""
        return self.ntc(search_tokens, dynamic_tokens)

    def forward(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        """Every output of both exported graphs, keyed by its ONNX output name."""
        out = self.predict(template_static, template_dynamic, search)
        result = {k: out[k] for k in GRAPH1_OUTPUTS}
        result[GRAPH2_OUTPUTS[0]] = self.confidence(out["search_tokens"], out["dynamic_tokens"])
        return result

    def example_inputs(self, batch: int = 1, generator: torch.Generator | None = None):
        """Random uint8 crops with the graph-1 input names and shapes."""
        c = self.config
        shapes = {
            "template_static": (batch, c.template_size, c.template_size, 3),
            "template_dynamic": (batch, c.template_size, c.template_size, 3),
            "search": (batch, c.search_size, c.search_size, 3),
        }
        return {
            name: torch.randint(0, 256, shapes[name], dtype=torch.uint8, generator=generator)
            for name in GRAPH1_INPUTS
        }


class PredictView(nn.Module):
    """``model.predict`` as a module's forward (what DDP and the exporter wrap)."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        return self.model.predict(template_static, template_dynamic, search)


class ConfidenceView(nn.Module):
    """``model.confidence`` (graph 2) as a module's forward."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, search_tokens, dynamic_tokens) -> torch.Tensor:
        return self.model.confidence(search_tokens, dynamic_tokens)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: MATrack) -> int:
    """FLOPs (2 x multiply-adds) of one batch-1 frame: graph 1 plus the NTC, counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = model.example_inputs()
    was_training = model.training
    model.eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(**inputs)
    model.train(was_training)
    return int(counter.get_total_flops())
