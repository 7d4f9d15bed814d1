"""Building blocks of the MATrack reference model: MLP, cross-attention (MHB), AKTG, O-ViT block,
center head and NTC. Attention is written out (no fused SDPA) because the AKTG edits the
attention map, and so every op exports to portable ONNX opsets."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

Span = tuple[int, int]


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

    def forward(self, query: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        q = _split_heads(self.q(self.norm_q(query)), self.heads)
        k, v = self.kv(self.norm_kv(context)).chunk(2, dim=-1)
        k, v = _split_heads(k, self.heads), _split_heads(v, self.heads)
        attn = torch.softmax((q @ k.transpose(-2, -1)) * self.scale, dim=-1)
        return query + self.proj(_merge_heads(attn @ v))


class MultiscaleHierarchyBlender(nn.Module):
    """MHB (paper eq. 1-3): template-internal cross-fusion, then search-template alignment.

    Interpretation: one CA module for the four template fusions (Zs<-Zd, Zd<-Zs, Zso<-Zdo,
    Zdo<-Zso) and one for the two search alignments (X<-Z, Xo<-Zo); the paper writes a single
    Phi_CA for all of them. The output keeps the 707-token order [x, x_o, z_s, z_d, z_so, z_do].
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.template_fusion = CrossAttention(dim, heads)
        self.search_alignment = CrossAttention(dim, heads)

    def forward(self, x, x_o, z_s, z_d, z_so, z_do) -> torch.Tensor:
        tf = self.template_fusion
        z_s2, z_d2 = tf(z_s, z_d), tf(z_d, z_s)
        z_so2, z_do2 = tf(z_so, z_do), tf(z_do, z_so)
        f_z = torch.cat([z_s2, z_d2], dim=1)
        f_zo = torch.cat([z_so2, z_do2], dim=1)
        f_r = self.search_alignment(x, f_z)
        f_ro = self.search_alignment(x_o, f_zo)
        return torch.cat([f_r, f_ro, f_z, f_zo], dim=1)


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

    def forward(self, local: torch.Tensor) -> torch.Tensor:
        """``local`` = self.local(f_i) for one group's tokens, shape (B, h, N, d) -> M (B, h, N)."""
        glob = local.mean(dim=2, keepdim=True).expand_as(local)
        alpha = torch.sigmoid(self.gate(torch.cat([local, glob], dim=-1)))
        fused = alpha * local + (1.0 - alpha) * glob
        logits = self.classifier(fused)
        if self.training:
            probs = F.gumbel_softmax(logits, tau=self.tau, hard=False, dim=-1)
        else:
            probs = torch.softmax(logits, dim=-1)
        return probs[..., 0]  # the "keep" class


def _gather(t: torch.Tensor, spans: tuple[Span, ...]) -> torch.Tensor:
    return torch.cat([t[:, :, a:b] for a, b in spans], dim=2)


class GroupedGatedAttention(nn.Module):
    """O-ViT attention: two independent softmax attentions with shared qkv/proj weights, one per
    token group (no masks), each corrected by the AKTG: AC = (A * M + A) V, M on the key axis.

    The correction is applied literally: rows of A(1 + M) are not renormalized (DESIGN.md sec. 2).
    """

    def __init__(self, dim: int, heads: int, aktg_hidden: int, tau: float) -> None:
        super().__init__()
        self.heads = heads
        self.scale = (dim // heads) ** -0.5
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.aktg = AdaptiveKeyTokenGate(dim // heads, aktg_hidden, tau)

    def forward(self, x: torch.Tensor, groups: tuple[tuple[Span, ...], ...]) -> torch.Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        local = self.aktg.local(_split_heads(x, self.heads))
        pieces: list[tuple[int, torch.Tensor]] = []
        for spans in groups:
            qg, kg, vg = _gather(q, spans), _gather(k, spans), _gather(v, spans)
            gate = self.aktg(_gather(local, spans))  # B, h, Ng
            attn = torch.softmax((qg @ kg.transpose(-2, -1)) * self.scale, dim=-1)
            out = (attn * gate.unsqueeze(2) + attn) @ vg
            start = 0
            for a, bnd in spans:
                pieces.append((a, out[:, :, start:start + bnd - a]))
                start += bnd - a
        pieces.sort(key=lambda p: p[0])
        return self.proj(_merge_heads(torch.cat([p for _, p in pieces], dim=2)))


class OViTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float, aktg_hidden: int, tau: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = GroupedGatedAttention(dim, heads, aktg_hidden, tau)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, groups: tuple[tuple[Span, ...], ...]) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), groups)
        return x + self.mlp(self.norm2(x))


def _conv_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True)
    )


class CenterHead(nn.Module):
    """OSTrack-style center head: three branches of 4 x Conv-BN-ReLU, then a 1x1 conv to
    score (1), size (2) and offset (2). Returns score logits, sigmoid size and raw offset."""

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
        return self.score(feat), torch.sigmoid(self.size(feat)), self.offset(feat)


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
