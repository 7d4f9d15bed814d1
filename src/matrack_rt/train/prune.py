"""Structured pruning of a trained edge model's state_dict: a narrower MLP in every O-ViT block and
narrower center-head branches, as the start of a fine-tuning stage for a faster model.

Measured on random-weight depth-3 edge graphs (int8, 1 thread, graph 1 alone): MLP ratio 4 -> 2 cut
9% of the time, head widths (96, 64, 32, 16) -> (48, 32, 16, 8) another 9%; the two together 19%.
Pruning keeps the units that carry the most weight (a magnitude criterion, as network slimming and
magnitude pruning do) so that fine-tuning starts close to the trained model instead of from scratch.
"""

from __future__ import annotations

import torch

from ..errors import ConfigError

Tensor = torch.Tensor
HEAD_BRANCHES = ("score", "size", "offset")


def mlp_unit_importance(fc1_weight: Tensor, fc2_weight: Tensor) -> Tensor:
    """Per hidden unit j: ||fc1.W[j, :]|| * ||fc2.W[:, j]|| (how much it can read times how much it writes)."""
    return fc1_weight.float().norm(dim=1) * fc2_weight.float().norm(dim=0)


def top_indices(score: Tensor, keep: int) -> Tensor:
    """The ``keep`` largest entries' indices, in ascending index order (kept units stay in order)."""
    return torch.topk(score, keep).indices.sort().values


def prune_mlp(state: dict[str, Tensor], depth: int, hidden: int) -> dict[str, Tensor]:
    """Every block's MLP narrowed to ``hidden`` units (fc1 rows and bias, fc2 columns)."""
    out = dict(state)
    for i in range(depth):
        p = f"blocks.{i}.mlp."
        w1, b1, w2 = state[p + "fc1.weight"], state[p + "fc1.bias"], state[p + "fc2.weight"]
        if not 1 <= hidden <= w1.shape[0]:
            raise ConfigError(f"mlp hidden must be in [1, {w1.shape[0]}] (block {i}'s), got {hidden}")
        keep = top_indices(mlp_unit_importance(w1, w2), hidden)
        out[p + "fc1.weight"], out[p + "fc1.bias"], out[p + "fc2.weight"] = w1[keep], b1[keep], w2[:, keep]
    return out


def prune_head(state: dict[str, Tensor], channels: tuple[int, int, int, int]) -> dict[str, Tensor]:
    """Each head branch's four Conv-BN-ReLU layers narrowed to ``channels``. Channel importance:
    |BatchNorm gamma| (its output scale) times the norm of the weights that read it in the next layer."""
    out = dict(state)
    for branch in HEAD_BRANCHES:
        p = f"head.{branch}."
        prev_keep = None
        for layer, width in enumerate(channels):
            conv, bn = f"{p}{layer}.0.weight", f"{p}{layer}.1."
            w = state[conv] if prev_keep is None else state[conv][:, prev_keep]
            if not 1 <= width <= w.shape[0]:
                raise ConfigError(f"head channels must be in [1, {w.shape[0]}] at layer {layer}, got {width}")
            nxt = state[f"{p}{layer + 1}.0.weight" if layer < 3 else f"{p}4.weight"]
            score = state[bn + "weight"].float().abs() * nxt.float().flatten(2).norm(dim=(0, 2))
            keep = top_indices(score, width)
            out[conv] = w[keep]
            for name in ("weight", "bias", "running_mean", "running_var"):
                out[bn + name] = state[bn + name][keep]
            prev_keep = keep
        out[f"{p}4.weight"] = state[f"{p}4.weight"][:, prev_keep]
    return out


def pruned_config(config: dict, mlp_hidden: int | None, head_channels: tuple[int, ...] | None) -> dict:
    """The checkpoint's configuration after pruning; refuses widths the model could not rebuild."""
    config = dict(config)
    if mlp_hidden is not None:
        if isinstance(mlp_hidden, bool) or not isinstance(mlp_hidden, int):
            raise ConfigError(f"mlp hidden must be an int, got {mlp_hidden!r}")
        ratio = mlp_hidden / config["embed_dim"]
        if int(config["embed_dim"] * ratio) != mlp_hidden:  # Mlp(dim, int(dim * mlp_ratio)) must give it back
            raise ConfigError(f"mlp hidden {mlp_hidden} is not representable as embed_dim * mlp_ratio")
        config["mlp_ratio"] = ratio
    if head_channels is not None:
        channels = tuple(head_channels)
        if len(channels) != 4 or not all(isinstance(c, int) and not isinstance(c, bool) for c in channels):
            raise ConfigError(f"head channels must be four ints, got {head_channels!r}")
        config["head_channels"] = list(channels)
    return config
