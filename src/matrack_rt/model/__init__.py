"""Torch side: the MATrack reference model (needs the ``torch`` extra)."""

from __future__ import annotations

from pathlib import Path

import torch

from ..config import CONFIGS, MATrackConfig, get_config
from ..errors import ModelFileError
from .checkpoint_filter import FilterReport, filter_vit_checkpoint
from .matrack import MATrack, count_flops, count_parameters

__all__ = [
    "MATrack", "build_model", "load_checkpoint", "save_checkpoint", "count_flops",
    "count_parameters", "filter_vit_checkpoint", "FilterReport", "load_pretrained_vit", "CONFIGS",
]


def build_model(config: str | MATrackConfig, seed: int | None = None) -> MATrack:
    cfg = get_config(config) if isinstance(config, str) else config
    if seed is not None:
        torch.manual_seed(seed)
    return MATrack(cfg)


def save_checkpoint(path: str | Path, model: MATrack, **extra) -> None:
    """Checkpoint = config dict + state_dict (+ plain-typed extras); no pickled classes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"config": model.config.to_dict(), "state_dict": model.state_dict(), **extra}, tmp)
    tmp.replace(path)  # atomic: a killed run never leaves half a checkpoint


def read_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt files
        raise ModelFileError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ckpt, dict) or "config" not in ckpt or "state_dict" not in ckpt:
        raise ModelFileError(f"{path} is not a matrack-rt checkpoint (needs 'config' and 'state_dict')")
    return ckpt


def load_checkpoint(path: str | Path) -> MATrack:
    """The reference model in eval mode from a checkpoint written by :func:`save_checkpoint`."""
    ckpt = read_checkpoint(path)
    model = MATrack(MATrackConfig.from_dict(ckpt["config"]))
    model.load_state_dict(ckpt["state_dict"])
    return model.eval()


def load_pretrained_vit(model: MATrack, source: dict) -> FilterReport:
    """Load timm/MAE or OSTrack/OTETrack ViT weights into ``model`` (non-strict), returning the report."""
    report = filter_vit_checkpoint(source, model.config, model.state_dict())
    model.load_state_dict(report.state_dict, strict=False)
    return report
