"""The MATrack reference model: preprocessing, overlapped patch embedding, MHB, O-ViT blocks with
AKTG, center head and NTC. Names of forward's arguments and of its outputs are the ONNX names."""

from __future__ import annotations

import torch
from torch import nn

from ..config import MATrackConfig
from ..graph_io import GRAPH1_OUTPUTS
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
        self.mhb = MultiscaleHierarchyBlender(c, config.mhb_heads, lay.sizes)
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
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.apply(trunc_normal_init)
        for p in (self.pos_search, self.pos_search_o, self.pos_template, self.pos_template_o):
            nn.init.trunc_normal_(p, std=0.02)
        # Score prior: start the centre map near 0.01 (as detection heads do) so early CE is stable.
        nn.init.constant_(self.head.score[-1].bias, -4.6)

    # Token order inside the blocks. Attention runs per group, so the order of tokens is free; it is
    # chosen so that each block's two groups are contiguous (one Split, no gather/scatter):
    #   even blocks [z, x, z_o, x_o] -> {x, z_s, z_d} | {x_o, z_so, z_do}
    #   odd blocks  [x, z_o, x_o, z] -> {x, z_so, z_do} | {x_o, z_s, z_d}
    # (z = [z_s, z_d], z_o = [z_so, z_do]); rotating the sequence by |z| switches between them.
    def block_order(self, i: int) -> tuple[str, ...]:
        return ("z", "x", "z_o", "x_o") if i % 2 == 0 else ("x", "z_o", "x_o", "z")

    def _group_sizes(self) -> dict[str, int]:
        lay = self.config.layout
        return {"x": lay.search, "x_o": lay.search_o, "z": 2 * lay.template, "z_o": 2 * lay.template_o}

    def _final_rows(self, i: int):
        """Rows the last block must produce (search tokens x and dynamic-template tokens z_d) in
        block ``i``'s order, per group, and where x and z_d land in that output."""
        n = self._group_sizes()
        n_zd = self.config.layout.template
        if i % 2 == 0:  # [z_s, z_d, x | z_o, x_o]: z_d and x are adjacent in group 1
            rows = ((n["z"] - n_zd, n["z"] + n["x"]), None)
            return rows, (n_zd, n_zd + n["x"]), (0, n_zd)
        total = sum(n.values())  # [x, z_o | x_o, z_s, z_d]: x opens group 1, z_d closes group 2
        rows = ((0, n["x"]), (total - n_zd, total))
        return rows, (0, n["x"]), (n["x"], n["x"] + n_zd)

    # --- pieces --------------------------------------------------------------------------------
    def preprocess(self, img: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) BGR 0..255 -> (B, 3, H, W) normalized RGB."""
        img = img.to(self.pixel_scale.dtype).permute(0, 3, 1, 2)
        img = img[:, [2, 1, 0]]
        return img * self.pixel_scale + self.pixel_shift

    def encode_templates(self, template_static, template_dynamic) -> torch.Tensor:
        """Template tokens [Z_s', Z_d', Z_so', Z_do'] (B, N_t, C): stem, positions, MHB fusion.
        Independent of the search frame, so the runtime computes them only when a template changes."""
        # both templates in one stem call (the stem's BatchNorm is frozen: batching changes nothing)
        z, z_o = self.patch_embed(self.preprocess(torch.cat([template_static, template_dynamic], dim=0)))
        (z_s, z_d), (z_so, z_do) = z.chunk(2, dim=0), z_o.chunk(2, dim=0)
        f_t = self.mhb.fuse_templates(z_s + self.pos_template, z_d + self.pos_template,
                                      z_so + self.pos_template_o, z_do + self.pos_template_o)
        return f_t if self.config.template_attention == "joint" else self.template_cache(f_t)

    # --- template_attention = "self": the template stream, cached ---------------------------------
    # Cache rows (B, R, C), R = config.template_token_rows: the search alignment's keys and values of
    # f_t, then per block the template stream's keys and gated values (both over [z, z_o]), then the
    # final-normed z_d. Keys and values are (B, h, N_t, d) stored as (B, N_t, C) by a plain reshape
    # (head-major, rows are not tokens): graph 1 reshapes them back, with no transpose per frame.
    def template_cache(self, f_t: torch.Tensor) -> torch.Tensor:
        """The template stream on the fused template tokens ``f_t`` [z_s, z_d, z_so, z_do]: blocks in
        which templates attend to templates only (each block's groups z and z_o), as one tensor."""
        b, n_t, c = f_t.shape
        packed = [kv.reshape(b, n_t, c) for kv in self.mhb.search_alignment.context_kv(f_t)]
        t, n_z = f_t, 2 * self.config.layout.template
        for block in self.blocks:
            t, k, v = block.forward_templates(t, n_z)
            packed += [k.reshape(b, n_t, c), v.reshape(b, n_t, c)]
        lay = self.config.layout
        packed.append(self.norm(t)[:, lay.template:2 * lay.template])  # z_d, for the NTC
        return torch.cat(packed, dim=1)

    def _unpack_cache(self, cache: torch.Tensor):
        """(alignment k, v), [(k, v) per block], z_d from ``template_cache``'s tensor."""
        lay, c, h = self.config.layout, self.config.embed_dim, self.config.num_heads
        n_t, b = 2 * lay.template + 2 * lay.template_o, cache.shape[0]
        n_kv = 2 * (1 + len(self.blocks))
        parts = cache.split([n_t] * n_kv + [lay.template], dim=1)
        mh = self.config.mhb_heads
        align = tuple(p.reshape(b, mh, n_t, c // mh) for p in parts[:2])
        blocks = [tuple(p.reshape(b, h, n_t, c // h) for p in parts[2 + 2 * i:4 + 2 * i])
                  for i in range(len(self.blocks))]
        return align, blocks, parts[-1]

    def _features_self(self, cache, search) -> tuple[torch.Tensor, torch.Tensor]:
        """``forward_features`` of the "self" model: the search tokens through the blocks, attending
        to themselves and to the cached template keys and values; z_d comes from the cache."""
        lay = self.config.layout
        align, blocks, z_d = self._unpack_cache(cache)
        x, x_o = self.patch_embed(self.preprocess(search))
        x, x_o = self.mhb.align_search_kv(x + self.pos_search, x_o + self.pos_search_o, *align)
        n_z = 2 * lay.template
        s, last = torch.cat([x, x_o], dim=1), len(self.blocks) - 1
        for i, (block, (k, v)) in enumerate(zip(self.blocks, blocks)):
            z_kv = (k[:, :, :n_z], v[:, :, :n_z])
            zo_kv = (k[:, :, n_z:], v[:, :, n_z:])
            # the groups of the joint model: even blocks x with z and x_o with z_o, odd blocks swapped
            context = (z_kv, zo_kv) if i % 2 == 0 else (zo_kv, z_kv)
            if i < last:
                s = block.forward_search(s, (lay.search, lay.search_o), context)
            else:  # the head reads x alone: x_o (queries and keys: the other group) is not needed
                s = block.forward_search(s[:, :lay.search], (lay.search,), context[:1])
        return self.norm(s), z_d

    def forward_features(self, template_tokens, search) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone: final-normed search tokens x (B, N_x, C) and dynamic-template tokens z_d (B, N_z, C)."""
        if self.config.template_attention == "self":
            return self._features_self(template_tokens, search)
        x, x_o = self.patch_embed(self.preprocess(search))
        x, x_o = self.mhb.align_search(x + self.pos_search, x_o + self.pos_search_o, template_tokens)
        n, n_z = self._group_sizes(), 2 * self.config.layout.template
        groups = {"x": x, "x_o": x_o, "z": template_tokens[:, :n_z], "z_o": template_tokens[:, n_z:]}
        tokens = torch.cat([groups[g] for g in self.block_order(0)], dim=1)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            if i % 2 == 1:  # even order -> odd order: z moves to the end
                tokens = torch.cat([tokens[:, n_z:], tokens[:, :n_z]], dim=1)
            elif i > 0:  # odd -> even: z back to the front
                tokens = torch.cat([tokens[:, -n_z:], tokens[:, :-n_z]], dim=1)
            first, second = self.block_order(i)[:2]
            split = n[first] + n[second]
            if i < last:
                tokens = block(tokens, split)
            else:
                rows, (xa, xb), (da, db) = self._final_rows(i)
                tokens = self.norm(block(tokens, split, rows))
        return tokens[:, xa:xb], tokens[:, da:db]

    def forward_head(self, search_tokens: torch.Tensor, dynamic_tokens: torch.Tensor) -> dict[str, torch.Tensor]:
        fs = self.config.feat_size
        feat = search_tokens.transpose(1, 2).reshape(search_tokens.shape[0], -1, fs, fs)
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
        """Graph-1 outputs plus the score logits the training loss needs, from the three crops."""
        return self.predict_tokens(self.encode_templates(template_static, template_dynamic), search)

    def predict_tokens(self, template_tokens, search) -> dict[str, torch.Tensor]:
        """The same from cached template tokens (graph 1)."""
        return self.forward_head(*self.forward_features(template_tokens, search))

    def confidence(self, search_tokens: torch.Tensor, dynamic_tokens: torch.Tensor) -> torch.Tensor:
        """Graph 2: NTC update confidence s_c in (0, 1), shape (B, 1)."""
        return self.ntc(search_tokens, dynamic_tokens)

    def forward(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        """Every output of both exported graphs, keyed by its ONNX output name (graph 2's template
        tokens for the same pair of templates)."""
        template_tokens = self.encode_templates(template_static, template_dynamic)
        out = self.predict_tokens(template_tokens, search)
        result = {k: out[k] for k in GRAPH1_OUTPUTS}
        result["confidence"] = self.confidence(out["search_tokens"], out["dynamic_tokens"])
        result["template_tokens"] = template_tokens
        return result

    def example_inputs(self, batch: int = 1, generator: torch.Generator | None = None):
        """Random uint8 crops: the three crops ``forward`` and ``predict`` take, by name."""
        c = self.config
        shapes = {
            "template_static": (batch, c.template_size, c.template_size, 3),
            "template_dynamic": (batch, c.template_size, c.template_size, 3),
            "search": (batch, c.search_size, c.search_size, 3),
        }
        return {
            name: torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
            for name, shape in shapes.items()
        }


class PredictView(nn.Module):
    """``model.predict`` as a module's forward (what DDP wraps)."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, template_static, template_dynamic, search) -> dict[str, torch.Tensor]:
        return self.model.predict(template_static, template_dynamic, search)


class ConfidenceView(nn.Module):
    """``model.confidence`` as a module's forward (what DDP wraps in the NTC stage)."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, search_tokens, dynamic_tokens) -> torch.Tensor:
        return self.model.confidence(search_tokens, dynamic_tokens)


class Graph1View(nn.Module):
    """Graph 1: (template_tokens, search) -> the GRAPH1_OUTPUTS, in that order."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, template_tokens, search):
        out = self.model.predict_tokens(template_tokens, search)
        return tuple(out[k] for k in GRAPH1_OUTPUTS)


class Graph2View(nn.Module):
    """Graph 2: (search_tokens, dynamic_tokens, template_static, template_dynamic) ->
    (confidence, template_tokens): the NTC's s_c, and the tokens of the candidate template pair."""

    def __init__(self, model: MATrack) -> None:
        super().__init__()
        self.model = model

    def forward(self, search_tokens, dynamic_tokens, template_static, template_dynamic):
        return (self.model.confidence(search_tokens, dynamic_tokens),
                self.model.encode_templates(template_static, template_dynamic))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_graph_flops(model: MATrack) -> tuple[int, int]:
    """FLOPs (2 x multiply-adds) of one batch-1 run of graph 1 and of graph 2, counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    inputs = model.example_inputs()
    was_training = model.training
    model.eval()
    with torch.no_grad():
        tokens = model.encode_templates(inputs["template_static"], inputs["template_dynamic"])
        out = model.predict_tokens(tokens, inputs["search"])
        with FlopCounterMode(display=False) as c1:
            model.predict_tokens(tokens, inputs["search"])
        with FlopCounterMode(display=False) as c2:
            Graph2View(model)(out["search_tokens"], out["dynamic_tokens"],
                              inputs["template_static"], inputs["template_dynamic"])
    model.train(was_training)
    return int(c1.get_total_flops()), int(c2.get_total_flops())


def count_flops(model: MATrack) -> int:
    """FLOPs of one frame with both graphs: an upper bound, as graph 2 (the NTC and the template
    encoding) runs at most every ``min_update_interval`` frames."""
    return sum(count_graph_flops(model))
