"""Building blocks of the MATrack reference model: MLP, cross-attention (MHB), AKTG, O-ViT block,
center head and NTC. Attention is written out (no fused SDPA) because the AKTG edits the
attention map, and so every op exports to portable ONNX opsets."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

Span = tuple[int, int]
# Additive attention bias for a key outside the query's group: finite so fp16/bf16 engines keep it
# (no -inf arithmetic), large enough that exp() underflows to exactly 0 in every float format.
MASKED = -1.0e4


def group_bias(query_groups: tuple[tuple[Span, ...], ...], key_groups: tuple[tuple[Span, ...], ...],
               nq: int, nk: int) -> torch.Tensor:
    """(nq, nk) additive bias: 0 where query group i meets key group i, ``MASKED`` elsewhere.

    Used by the MHB to run several small query/context pairs as one masked attention (fewer graph
    nodes for the same numbers). Masked keys get weight exactly 0."""
    bias = torch.full((nq, nk), MASKED)
    for qs, ks in zip(query_groups, key_groups, strict=True):
        for qa, qb in qs:
            for ka, kb in ks:
                bias[qa:qb, ka:kb] = 0.0
    return bias


class Mlp(nn.Module):
    def __init__(self, dim_in: int, hidden: int, dim_out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim_in, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim_out or dim_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    b, n, c = x.shape
    return x.reshape(b, n, heads, c // heads).transpose(1, 2)  # B, h, N, d


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    b, h, n, d = x.shape
    return x.transpose(1, 2).reshape(b, n, h * d)


class CrossAttention(nn.Module):
    """Multi-head cross-attention Phi_CA(query, context) of the MHB: query gives Q, context K and V.

    Interpretation (DESIGN.md section 2): pre-norm with a residual, ``query + CA(LN(q), LN(c))``,
    so the MHB starts near identity and the O-ViT sees ordinary ViT tokens early in training.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, context: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """``bias`` (Nq, Nk), from ``group_bias``: several independent query/context pairs in one call."""
        return self.attend(query, *self.context_kv(context), bias)

    def context_kv(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values (B, h, Nk, d) of ``context``: what a cache keeps for a context that does not change."""
        k, v = self.kv(self.norm_kv(context)).chunk(2, dim=-1)
        return _split_heads(k, self.heads), _split_heads(v, self.heads)

    def attend(self, query: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
               bias: torch.Tensor | None = None) -> torch.Tensor:
        q = _split_heads(self.q(self.norm_q(query)), self.heads)
        scores = (q @ k.transpose(-2, -1)) * self.scale
        attn = torch.softmax(scores if bias is None else scores + bias, dim=-1)
        return query + self.proj(_merge_heads(attn @ v))


class MultiscaleHierarchyBlender(nn.Module):
    """MHB (paper eq. 1-3): template-internal cross-fusion, then search-template alignment.

    Interpretation: one CA module for the four template fusions (Zs<-Zd, Zd<-Zs, Zso<-Zdo,
    Zdo<-Zso) and one for the two search alignments (X<-Z, Xo<-Zo); the paper writes a single
    Phi_CA for all of them. The four fusions run as one masked call on the 4 template groups, the two
    alignments as another (``group_bias``): the same numbers as six separate calls, fewer graph nodes.
    The fusion needs no search frame, so it is its own method (graph 2); the alignment runs per frame.
    """

    def __init__(self, dim: int, heads: int, sizes: tuple[int, int, int, int, int, int]) -> None:
        super().__init__()
        self.template_fusion = CrossAttention(dim, heads)
        self.search_alignment = CrossAttention(dim, heads)
        n_x, n_xo, n_z, _, n_zo, _ = sizes
        # template tokens [z_s, z_d, z_so, z_do]: each group attends to its partner
        zs, zd = (0, n_z), (n_z, 2 * n_z)
        zso, zdo = (2 * n_z, 2 * n_z + n_zo), (2 * n_z + n_zo, 2 * n_z + 2 * n_zo)
        n_t = 2 * n_z + 2 * n_zo
        self.register_buffer("fusion_bias", group_bias(((zs,), (zd,), (zso,), (zdo,)),
                                                       ((zd,), (zs,), (zdo,), (zso,)), n_t, n_t), persistent=False)
        # search tokens [x, x_o] against [f_z, f_zo]
        self.register_buffer("alignment_bias", group_bias((((0, n_x),), ((n_x, n_x + n_xo),)),
                                                          (((0, 2 * n_z),), ((2 * n_z, n_t),)), n_x + n_xo, n_t),
                             persistent=False)

    def fuse_templates(self, z_s, z_d, z_so, z_do) -> torch.Tensor:
        """Eq. 1-2: [Z_s', Z_d', Z_so', Z_do'] (B, N_t, C). Needs no search frame: the runtime computes
        it once per template (graph 2) and graph 1 takes it as an input."""
        z = torch.cat([z_s, z_d, z_so, z_do], dim=1)
        return self.template_fusion(z, z, self.fusion_bias)

    def align_search(self, x, x_o, f_t) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 3: F_R = CA(X, F_Z), F_Ro = CA(X_o, F_Zo), with ``f_t`` from ``fuse_templates``."""
        f_r = self.search_alignment(torch.cat([x, x_o], dim=1), f_t, self.alignment_bias)
        n_x = x.shape[1]
        return f_r[:, :n_x], f_r[:, n_x:]

    def align_search_kv(self, x, x_o, k, v) -> tuple[torch.Tensor, torch.Tensor]:
        """The same from the alignment's keys and values of ``f_t`` (``search_alignment.context_kv``)."""
        f_r = self.search_alignment.attend(torch.cat([x, x_o], dim=1), k, v, self.alignment_bias)
        n_x = x.shape[1]
        return f_r[:, :n_x], f_r[:, n_x:]


class AdaptiveKeyTokenGate(nn.Module):
    """AKTG (paper eq. 4-9): a per-head key-token map M_i in [0, 1]^N from the block's input.

    Works on one head's sub-feature f_i (N x C/h); weights are shared across heads.
    Interpretations: local and global paths share one MLP (the paper writes the same MLP(f_i) in
    both), so global = token-mean of local; alpha passes a sigmoid so it is a weight in (0, 1);
    the token mean is taken over the tokens of one attention group, so grouped attention stays
    grouped. Gumbel noise only in training; eval (and every export) uses the plain softmax.
    """

    def __init__(self, head_dim: int, hidden: int, tau: float = 1.0) -> None:
        super().__init__()
        self.tau = tau
        self.local = Mlp(head_dim, hidden, head_dim)
        self.gate = Mlp(2 * head_dim, hidden, head_dim)
        self.classifier = Mlp(head_dim, hidden, 2)

    def forward(self, local: torch.Tensor, glob: torch.Tensor | None = None) -> torch.Tensor:
        """``local`` = self.local(f_i), shape (B, h, N, d) -> M (B, h, N). ``glob``: each token's
        group mean of ``local``, same shape; None: all N tokens are one group."""
        if glob is None:
            glob = local.mean(dim=2, keepdim=True).expand_as(local)
        alpha = torch.sigmoid(self.gate(torch.cat([local, glob], dim=-1)))
        fused = glob + alpha * (local - glob)  # = alpha * local + (1 - alpha) * glob
        if self.training:
            logits = self.classifier(fused)
            return F.gumbel_softmax(logits, tau=self.tau, hard=False, dim=-1)[..., 0]  # the "keep" class
        # softmax([l0, l1])[0] = sigmoid(l0 - l1): one output column instead of Softmax + Gather
        fc2 = self.classifier.fc2
        hidden = self.classifier.act(self.classifier.fc1(fused))
        return torch.sigmoid(F.linear(hidden, fc2.weight[:1] - fc2.weight[1:], fc2.bias[:1] - fc2.bias[1:]))[..., 0]


class GroupedGatedAttention(nn.Module):
    """O-ViT attention: two independent softmax attentions with shared qkv/proj weights, one per
    token group (no masks), each corrected by the AKTG: AC = (A * M + A) V, M on the key axis.

    The correction is applied literally: rows of A(1 + M) are not renormalized (DESIGN.md sec. 2).
    The caller orders the tokens so that the two groups are contiguous, ``[0, split)`` and
    ``[split, N)`` (``MATrack`` rotates the token order between blocks): one Split per tensor instead
    of a Slice/Concat chain per group in the exported graph.
    """

    def __init__(self, dim: int, heads: int, aktg_hidden: int, tau: float) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.aktg = AdaptiveKeyTokenGate(dim // heads, aktg_hidden, tau)

    def forward(self, x: torch.Tensor, split: int, rows: tuple[Span | None, Span | None] | None = None) -> torch.Tensor:
        """``rows``: the query rows wanted, one span (global token indices) or None (no rows) per
        group; None: all rows. Keys, values and the AKTG map always cover the whole group, so the
        rows that are kept are exact."""
        return self.grouped(x, split, rows)[0]

    def grouped(self, x: torch.Tensor, split: int, rows: tuple[Span | None, Span | None] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``forward``'s output with the keys and gated values (B, h, N, d) it attended to."""
        sizes = (split, x.shape[1] - split)
        q, k, v = self.gated_qkv(x, sizes)
        outs = []
        for i, (qg, kg, vg) in enumerate(zip(q.split(sizes, dim=2), k.split(sizes, dim=2), v.split(sizes, dim=2))):
            if rows is not None:
                if rows[i] is None:
                    continue
                offset = 0 if i == 0 else split
                qg = qg[:, :, rows[i][0] - offset:rows[i][1] - offset]
            outs.append(self._attend(qg, kg, vg))
        return self.proj(_merge_heads(torch.cat(outs, dim=2))), k, v

    def gated_qkv(self, x: torch.Tensor, sizes: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Queries, keys and AKTG-gated values (B, h, N, d) of tokens whose contiguous attention groups
        have ``sizes``; each group's AKTG mean is taken over that group."""
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        local = self.aktg.local(_split_heads(x, self.heads))
        if len(sizes) == 1:
            glob = local.mean(dim=2, keepdim=True).expand_as(local)
        else:
            glob = torch.cat([g.mean(dim=2, keepdim=True).expand_as(g) for g in local.split(sizes, dim=2)], dim=2)
        gate = self.aktg(local, glob)  # B, h, N: each key's keep weight, AKTG means taken per group
        # (A * M + A) V with M on the key axis is A ((1 + M) * V): scaling the value rows once
        # (N x d) instead of each group's N x N map gives the same product in fewer, smaller ops.
        return q, k, v * (1.0 + gate).unsqueeze(-1)

    def _attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        return torch.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1) @ v

    def with_context(self, x: torch.Tensor, sizes: tuple[int, ...],
                     context: tuple[tuple[torch.Tensor, torch.Tensor], ...]) -> torch.Tensor:
        """Search-stream attention of ``template_attention = "self"``: each group of ``x`` (contiguous,
        ``sizes``) attends to itself and to its ``context`` (keys, gated values (B, h, n, d): the
        template stream's, cached), one pair per group."""
        q, k, v = self.gated_qkv(x, sizes)
        if len(sizes) == 1:
            groups = ((q, k, v),)
        else:
            groups = tuple(zip(q.split(sizes, dim=2), k.split(sizes, dim=2), v.split(sizes, dim=2)))
        outs = [self._attend(qg, torch.cat([kg, kc], dim=2), torch.cat([vg, vc], dim=2))
                for (qg, kg, vg), (kc, vc) in zip(groups, context, strict=True)]
        return self.proj(_merge_heads(outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)))


class OViTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, aktg_hidden: int, tau: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = GroupedGatedAttention(dim, heads, aktg_hidden, tau)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, split: int, rows: tuple[Span | None, Span | None] | None = None) -> torch.Tensor:
        """Tokens with the two attention groups at ``[0, split)`` and ``[split, N)``. With ``rows``
        (a span or None per group), only those tokens come out, in that order: the last block
        computes just the tokens the head and the NTC read."""
        out = self.attn(self.norm1(x), split, rows)
        if rows is not None:
            kept = [x[:, r[0]:r[1]] for r in rows if r is not None]
            x = kept[0] if len(kept) == 1 else torch.cat(kept, dim=1)
        x = x + out
        return x + self.mlp(self.norm2(x))

    def forward_templates(self, t: torch.Tensor, split: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Template stream of ``template_attention = "self"``: two template groups ``[0, split)``,
        ``[split, N)``, each attending to itself alone. Returns the block's output and the keys and
        gated values (B, h, N, d) the search stream attends to (``with_context``)."""
        out, k, v = self.attn.grouped(self.norm1(t), split)
        t = t + out
        return t + self.mlp(self.norm2(t)), k, v

    def forward_search(self, x: torch.Tensor, sizes: tuple[int, ...],
                       context: tuple[tuple[torch.Tensor, torch.Tensor], ...]) -> torch.Tensor:
        """Search stream of ``template_attention = "self"``: see ``GroupedGatedAttention.with_context``."""
        x = x + self.attn.with_context(self.norm1(x), sizes, context)
        return x + self.mlp(self.norm2(x))


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)
    )


class CenterHead(nn.Module):
    """OSTrack-style center head: three branches of 4 x Conv-BN-ReLU, then a 1x1 conv to
    score (1), size (2) and offset (2). Returns score logits, sigmoid size and raw offset.

    In eval (and so in every export) the three branches run as one stack of grouped convolutions:
    the first layers' weights concatenated, later layers with groups=3, BatchNorm folded into the
    weights: the same numbers as three separate branches, in 5 graph nodes instead of 15."""

    def __init__(self, dim: int, channels: tuple[int, int, int, int]) -> None:
        super().__init__()

        def branch(out: int) -> nn.Sequential:
            widths = (dim, *channels)
            layers = [_conv_bn_relu(widths[i], widths[i + 1]) for i in range(4)]
            return nn.Sequential(*layers, nn.Conv2d(channels[-1], out, 1))

        self.score = branch(1)
        self.size = branch(2)
        self.offset = branch(2)

    def forward(self, feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.training:
            return self.score(feat), torch.sigmoid(self.size(feat)), self.offset(feat)
        branches = (self.score, self.size, self.offset)
        x = feat
        for i in range(4):
            weights, biases = zip(*(_folded_conv_bn(b[i][0], b[i][1]) for b in branches))
            # layer 0 reads the shared input (a dense conv); later layers read their own third
            x = torch.relu(F.conv2d(x, torch.cat(weights), torch.cat(biases), padding=1, groups=1 if i == 0 else 3))
        # final 1x1 convs (1, 2, 2 outputs): a block-diagonal 1x1 conv, outputs split afterwards
        finals = [b[4] for b in branches]
        c = finals[0].in_channels
        w = torch.zeros(5, 3 * c, 1, 1, dtype=x.dtype, device=x.device)
        w[0:1, :c], w[1:3, c:2 * c], w[3:5, 2 * c:] = finals[0].weight, finals[1].weight, finals[2].weight
        out = F.conv2d(x, w, torch.cat([f.bias for f in finals]))
        return out[:, 0:1], torch.sigmoid(out[:, 1:3]), out[:, 3:5]


def _folded_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv (no bias) followed by eval-mode BatchNorm, as one conv's weight and bias."""
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return conv.weight * scale.view(-1, 1, 1, 1), bn.bias - bn.running_mean * scale


class NighttimeTemplateCalibrator(nn.Module):
    """NTC (paper eq. 10-13): offset-attention between the final dynamic-template tokens (queries)
    and the final search tokens (keys/values), giving the update confidence s_c in (0, 1).

    Interpretation (PCT offset-attention): the paper's V_n - Attn has mismatched row counts
    (256 vs 64); the offset is taken on the query side, P_v(f_Zdf) - Attn. s_c = sigmoid(MLP of
    the token mean of f_O).

    Interpretation of InsNorm: each token is an instance, normalized over its channels. Normalizing
    each channel over the tokens instead (InstanceNorm1d on (B, C, N)) makes every channel zero-mean
    and unit-variance across tokens, so ReLU-then-token-mean is ~0.4 whatever the input: measured on
    the trained edge model, s_c stayed at 0.60 +- 0.01 on good and drifting templates alike and
    the NTC stage did not learn (BCE stuck at ln 2).
    """

    def __init__(self, dim: int, ntc_dim: int) -> None:
        super().__init__()
        self.scale = ntc_dim ** -0.5
        self.q = nn.Linear(dim, ntc_dim)
        self.k = nn.Linear(dim, ntc_dim)
        self.v = nn.Linear(dim, ntc_dim)
        self.linear = nn.Linear(ntc_dim, ntc_dim)
        self.norm = nn.LayerNorm(ntc_dim)  # per token, over channels (same weight/bias shapes as before)
        self.mlp = Mlp(ntc_dim, ntc_dim, 1)

    def forward(self, search_tokens: torch.Tensor, dynamic_tokens: torch.Tensor) -> torch.Tensor:
        q = self.q(dynamic_tokens)
        k, v = self.k(search_tokens), self.v(search_tokens)
        attn = torch.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1) @ v
        offset = self.v(dynamic_tokens) - attn
        f_o = torch.relu(self.norm(self.linear(offset))).mean(dim=1)  # B, N, C -> B, C
        return torch.sigmoid(self.mlp(f_o))  # B, 1


def trunc_normal_init(module: nn.Module) -> None:
    """ViT initialization (timm): truncated normal 0.02 for linear layers, kaiming for convs."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Conv2d):
        nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        if module.bias is not None:
            nn.init.zeros_(module.bias)


def resample_pos_table(table: torch.Tensor, new_side: int) -> torch.Tensor:
    """Resize a (1, S*S, C) positional table to (1, new_side**2, C) bicubically."""
    n, c = table.shape[-2:]
    side = int(round(math.sqrt(n)))
    if side * side != n:
        raise ValueError(f"positional table with {n} tokens is not a square grid")
    if side == new_side:
        return table.reshape(1, n, c)
    grid = table.reshape(1, side, side, c).permute(0, 3, 1, 2).float()
    grid = F.interpolate(grid, size=(new_side, new_side), mode="bicubic", align_corners=False)
    return grid.permute(0, 2, 3, 1).reshape(1, new_side * new_side, c)


def sample_pos_table(table: torch.Tensor, new_side: int, scale: float) -> torch.Tensor:
    """A (1, S*S, C) positional table read at the places a (new_side x new_side) token grid falls on
    (1, new_side**2, C), both grids centred on the crop's centre; ``scale`` = the new grid's token step
    in old token steps (frame px per token, new / old). Bilinear; positions beyond the old grid take
    its edge.

    For a search crop resized with the same context factor the step grows (the same field, fewer
    tokens); for a smaller crop at the same frame scale (factor shrunk with the size) the step stays 1
    and the new tokens sit between the old ones: 8 -> 7 tokens reads the means of 2 x 2 neighbours.
    ``resample_pos_table`` stays the one for foreign ViT tables (a resize over the same field, bicubic,
    as timm does); this one is for moving our own model's crop, where only the geometry decides."""
    n, c = table.shape[-2:]
    side = int(round(math.sqrt(n)))
    if side * side != n:
        raise ValueError(f"positional table with {n} tokens is not a square grid")
    if not isinstance(new_side, int) or new_side < 1 or not scale > 0:
        raise ValueError(f"need new_side >= 1 and scale > 0, got {new_side!r}, {scale!r}")
    if side == 1:
        return table.reshape(1, 1, c).float().expand(1, new_side * new_side, c).clone()
    u = ((torch.arange(new_side, dtype=torch.float64) - (new_side - 1) / 2) * scale + (side - 1) / 2).clamp(0, side - 1)
    lo = u.floor().long().clamp(max=side - 2)
    w, hi = (u - lo).float(), lo + 1
    grid = table.reshape(side, side, c).float()
    rows = grid[lo] * (1 - w)[:, None, None] + grid[hi] * w[:, None, None]  # new rows, old columns
    out = rows[:, lo] * (1 - w)[None, :, None] + rows[:, hi] * w[None, :, None]
    return out.reshape(1, new_side * new_side, c)
