"""Training of the reference model (torch extra)."""

from .trainer import TrainConfig, train

__all__ = ["TrainConfig", "train"]
