"""Named MATrack configurations (torch-free, so the exporter, runtime and docs share one source).

A configuration fixes the crop sizes, the Overlapped-ViT layout and the widths of every module.
``base`` is the paper's layout (DESIGN.md section 1); ``small`` and ``tiny`` keep that layout with
ViT-S / ViT-Ti widths; ``edge`` is ours, sized for real-time use on a small CPU (DESIGN.md section 5).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# "patch": the paper's O-ViT patch conv; "mobilenet_v2": ImageNet MobileNetV2 to stride 8 (ours).
STEMS = ("patch", "mobilenet_v2")
TEMPLATE_ATTENTION = ("joint", "self")  # MATrackConfig.template_attention


@dataclass(frozen=True)
class TokenLayout:
    """Token counts and offsets of the 6 groups, in the order ``[x, x_o, z_s, z_d, z_so, z_do]``."""

    search: int
    search_o: int
    template: int
    template_o: int

    @property
    def sizes(self) -> tuple[int, int, int, int, int, int]:
        t, to = self.template, self.template_o
        return (self.search, self.search_o, t, t, to, to)

    @property
    def total(self) -> int:
        return sum(self.sizes)

    def span(self, group: str) -> tuple[int, int]:
        """``(start, stop)`` of a group: one of x, x_o, z_s, z_d, z_so, z_do."""
        names = ("x", "x_o", "z_s", "z_d", "z_so", "z_do")
        if group not in names:
            raise ConfigError(f"unknown token group {group!r}; expected one of {names}")
        i = names.index(group)
        start = sum(self.sizes[:i])
        return start, start + self.sizes[i]


@dataclass(frozen=True)
class MATrackConfig:
    """Everything that defines a MATrack model.

    Args:
        name: configuration name, written into the exported graphs.
        search_size: side of the square search crop in pixels (multiple of 16).
        template_size: side of the static and dynamic template crops (multiple of 16).
        search_factor: search crop side = sqrt(w*h) * search_factor.
        template_factor: template crop side = sqrt(w*h) * template_factor.
        search_min_side: least side of the search region in frame pixels (ours; 0 = off, OSTrack's
            rule alone). A 5 px target gives a 20 px region at factor 4, which a target moving 10 px
            per frame leaves at once; with a floor the region stays wide and the target is smaller
            in the crop. The runtime and the training crops apply the same rule (graph metadata).
        template_min_side: least side of the template region in frame pixels (ours; 0 = off, as
            files exported before it). With only the search floor, a target of side s under
            L = search_min_side / search_factor px is drawn L / s times larger in the template than in
            the search crop; ``search_min_side * template_size / search_size`` keeps the scales equal.
        embed_dim, depth, num_heads, mlp_ratio: O-ViT width, number of blocks, heads, MLP ratio.
        mhb_heads: heads of the MHB cross-attentions.
        aktg_hidden: hidden width of the AKTG MLPs (they act on one head's C/h channels).
        head_channels: the four Conv-BN-ReLU widths of each center-head branch.
        ntc_dim: width of the NTC projections.
        update_low, update_high: NTC update band [low, high] for s_c (DESIGN.md section 2).
        gumbel_tau: temperature of the AKTG Gumbel-softmax (training only).
        stem: how pixels become tokens. ``"patch"`` is the paper's O-ViT patch embedding (one
            16x16 conv with stride 8). ``"mobilenet_v2"`` (ours, for edge models) is ImageNet
            MobileNetV2's stride-8 stage followed by a 2x2 conv with stride 1: the same 16 px / 8 px
            grid of ordinary and O-patches, with pretrained features under it.
        template_attention: who the template tokens attend to inside the O-ViT blocks. ``"joint"``
            (the paper's one-stream blocks): every token of a group attends to the whole group,
            search tokens included. ``"self"`` (ours, for speed; MixFormer's asymmetric attention):
            template queries attend to their own templates only, so the template stream does not
            depend on the search frame; graph 2 runs it once per template pair and hands graph 1 its
            keys and values (``template_token_rows``), and graph 1 runs the blocks on the search
            tokens alone. Each stream's AKTG takes its group mean over its own tokens.
    """

    name: str
    search_size: int = 256
    template_size: int = 128
    search_factor: float = 4.0
    template_factor: float = 2.0
    search_min_side: int = 0
    template_min_side: int = 0
    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    mhb_heads: int = 12
    aktg_hidden: int = 64
    head_channels: tuple[int, int, int, int] = (256, 128, 64, 32)
    ntc_dim: int = 256
    update_low: float = 0.5
    update_high: float = 1.0
    gumbel_tau: float = 1.0
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    stem: str = "patch"
    template_attention: str = "joint"
    # Fixed by the O-ViT: one 16x16 conv with stride 8 (DESIGN.md section 1).
    patch_size: int = field(default=16, init=False)
    patch_stride: int = field(default=8, init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "head_channels", tuple(int(c) for c in self.head_channels))
        object.__setattr__(self, "mean", tuple(float(v) for v in self.mean))
        object.__setattr__(self, "std", tuple(float(v) for v in self.std))
        for key in ("search_size", "template_size"):
            v = getattr(self, key)
            if not isinstance(v, int) or v < 32 or v % 16:
                raise ConfigError(f"{key} must be an int >= 32 and a multiple of 16, got {v!r}")
        for key in ("search_factor", "template_factor", "mlp_ratio", "gumbel_tau"):
            v = getattr(self, key)
            if not isinstance(v, (int, float)) or not v > 0:
                raise ConfigError(f"{key} must be a positive number, got {v!r}")
        for key in ("search_min_side", "template_min_side"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ConfigError(f"{key} must be an int >= 0 (frame pixels; 0 = off), got {v!r}")
        for key in ("embed_dim", "depth", "num_heads", "mhb_heads", "aktg_hidden", "ntc_dim"):
            v = getattr(self, key)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"{key} must be a positive int, got {v!r}")
        for key in ("num_heads", "mhb_heads"):
            if self.embed_dim % getattr(self, key):
                raise ConfigError(
                    f"embed_dim ({self.embed_dim}) must be divisible by {key} ({getattr(self, key)})"
                )
        if len(self.head_channels) != 4 or min(self.head_channels) < 1:
            raise ConfigError(f"head_channels must be 4 positive ints, got {self.head_channels!r}")
        if not 0.0 <= self.update_low < self.update_high <= 1.0:
            raise ConfigError(
                "NTC update band must satisfy 0 <= update_low < update_high <= 1, "
                f"got [{self.update_low}, {self.update_high}]"
            )
        if self.stem not in STEMS:
            raise ConfigError(f"stem must be one of {STEMS}, got {self.stem!r}")
        if self.template_attention not in TEMPLATE_ATTENTION:
            raise ConfigError(
                f"template_attention must be one of {TEMPLATE_ATTENTION}, got {self.template_attention!r}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ConfigError(f"mean/std must be 3 values with std > 0, got {self.mean}, {self.std}")

    # --- derived layout -------------------------------------------------------------------------
    def grid(self, size: int) -> int:
        """Side of the overlapped conv grid for a crop of ``size`` px (no padding)."""
        return (size - self.patch_size) // self.patch_stride + 1

    @property
    def feat_size(self) -> int:
        """Side of the ordinary search-token grid = the score map (output stride 16)."""
        return (self.grid(self.search_size) + 1) // 2

    @property
    def output_stride(self) -> int:
        return self.search_size // self.feat_size

    @property
    def layout(self) -> TokenLayout:
        gs, gt = self.grid(self.search_size), self.grid(self.template_size)
        so, to = (gs + 1) // 2, (gt + 1) // 2
        return TokenLayout(search=so * so, search_o=(gs // 2) ** 2, template=to * to,
                           template_o=(gt // 2) ** 2)

    @property
    def template_token_rows(self) -> int:
        """Rows of graph 1's ``template_tokens`` input (each ``embed_dim`` wide). ``"joint"``: the MHB's
        fused template tokens [z_s, z_d, z_so, z_do]. ``"self"``: the template stream's cache, the
        search alignment's keys and values, each block's template keys and gated values (2 x N_t rows
        each), and the final dynamic-template tokens (``MATrack.template_cache``)."""
        lay = self.layout
        n_t = 2 * lay.template + 2 * lay.template_o
        if self.template_attention == "joint":
            return n_t
        return 2 * n_t * (1 + self.depth) + lay.template

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("patch_size")
        d.pop("patch_stride")
        if d["template_attention"] == "joint":  # left out: files and checkpoints from before it keep their ids
            d.pop("template_attention")
        d["head_channels"] = list(d["head_channels"])
        d["mean"], d["std"] = list(d["mean"]), list(d["std"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MATrackConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"config must be a dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown config keys {unknown}; allowed: {sorted(known)}")
        if "name" not in d:
            raise ConfigError("config dict needs a 'name'")
        return cls(**d)

    def replace(self, **changes: Any) -> MATrackConfig:
        return dataclasses.replace(self, **changes)


CONFIGS: dict[str, MATrackConfig] = {
    # The paper: ViT-B, templates 128 / search 256 -> 707 tokens.
    "base": MATrackConfig("base"),
    "small": MATrackConfig("small", embed_dim=384, num_heads=6, mhb_heads=6),
    "tiny": MATrackConfig("tiny", embed_dim=192, num_heads=3, mhb_heads=3),
    # Ours (not in the paper): search 128 / templates 64 -> 163 tokens, 4 narrow blocks and a narrow
    # head, about 1 GFLOP per frame, for real-time tracking on a 2-core CPU (DESIGN.md section 5),
    # on an ImageNet MobileNetV2 stem (a ViT trained from scratch on 2 cores did not track real video).
    "edge": MATrackConfig(
        "edge", search_size=128, template_size=64, embed_dim=192, depth=4, num_heads=3,
        mhb_heads=3, aktg_hidden=32, head_channels=(96, 64, 32, 16), ntc_dim=96, stem="mobilenet_v2",
    ),
    # The same with the paper's patch embedding, trained from scratch (the first shipped model).
    "edge_patch": MATrackConfig(
        "edge_patch", search_size=128, template_size=64, embed_dim=192, depth=4, num_heads=3,
        mhb_heads=3, aktg_hidden=32, head_channels=(96, 64, 32, 16), ntc_dim=96,
    ),
}


def get_config(name: str) -> MATrackConfig:
    if name not in CONFIGS:
        raise ConfigError(f"unknown configuration {name!r}; expected one of {sorted(CONFIGS)}")
    return CONFIGS[name]
