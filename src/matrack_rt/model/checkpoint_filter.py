"""Load foreign ViT checkpoints into the O-ViT: one pure ``state_dict -> state_dict`` function.

Handles timm / MAE naming (``patch_embed.proj``, ``pos_embed``, ``blocks.N.attn.qkv``, ``norm``) and
OSTrack / OTETrack naming (the same under a ``backbone.`` prefix, often inside ``net`` or ``model``;
``pos_embed_z`` / ``pos_embed_x`` tables). Positional tables are resampled bicubically to each
group's grid; the 16x16 patch conv is kept as it is (the O-ViT uses it with stride 8).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

from ..config import MATrackConfig
from .layers import resample_pos_table

_WRAPPERS = ("net", "model", "state_dict")
_PREFIXES = ("module.", "backbone.", "encoder.")
_BLOCK_KEY = re.compile(r"^blocks\.(\d+)\.(norm1|norm2|attn\.qkv|attn\.proj|mlp\.fc1|mlp\.fc2)\.(weight|bias)$")


@dataclass(frozen=True)
class FilterReport:
    state_dict: dict[str, torch.Tensor]
    missing: list[str]  # model keys the source did not provide
    unexpected: list[str]  # source keys that map to nothing in the model


def _unwrap(sd: dict) -> dict:
    for key in _WRAPPERS:
        if key in sd and isinstance(sd[key], dict):
            return _unwrap(sd[key])
    return sd


def _strip(key: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in _PREFIXES:
            if key.startswith(p):
                key, changed = key[len(p):], True
    return key


def _drop_cls(table: torch.Tensor) -> torch.Tensor:
    n = table.shape[-2]
    side = int(round(n ** 0.5))
    return table[..., 1:, :] if side * side != n else table


def filter_vit_checkpoint(
    source: dict, config: MATrackConfig, model_state: dict[str, torch.Tensor]
) -> FilterReport:
    """Map a timm/MAE or OSTrack/OTETrack ViT state dict onto the keys of ``model_state``.

    ``model_state`` is the target model's own state dict (for key names and shapes). Blocks beyond
    the model's depth, the cls token and heads of other designs end up in ``unexpected``.
    """
    src = {_strip(k): v for k, v in _unwrap(source).items() if isinstance(v, torch.Tensor)}
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()
    lay = config.layout
    grids = {
        "pos_search": int(lay.search ** 0.5), "pos_search_o": int(lay.search_o ** 0.5),
        "pos_template": int(lay.template ** 0.5), "pos_template_o": int(lay.template_o ** 0.5),
    }
    # Positional tables: a single ViT table feeds all four groups; OSTrack's x / z tables feed
    # the search and template groups respectively.
    search_table = src.get("pos_embed_x", src.get("pos_embed"))
    template_table = src.get("pos_embed_z", src.get("pos_embed"))
    for name, table, src_key in (
        ("pos_search", search_table, "pos_embed_x"), ("pos_search_o", search_table, "pos_embed_x"),
        ("pos_template", template_table, "pos_embed_z"), ("pos_template_o", template_table, "pos_embed_z"),
    ):
        if table is not None and table.shape[-1] == model_state[name].shape[-1]:
            out[name] = resample_pos_table(_drop_cls(table), grids[name]).to(model_state[name].dtype)
            used.add(src_key if src_key in src else "pos_embed")
    for key, value in src.items():
        target = None
        if key in ("patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight", "norm.bias"):
            target = key
        elif _BLOCK_KEY.match(key):
            target = key
        if target is not None and target in model_state and model_state[target].shape == value.shape:
            out[target] = value.to(model_state[target].dtype)
            used.add(key)
    missing = sorted(k for k in model_state if k not in out)
    unexpected = sorted(k for k in src if k not in used)
    return FilterReport(out, missing, unexpected)
