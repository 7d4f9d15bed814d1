"""Evaluation: dataset readers, pysot-style one-pass metrics, the runner (torch-free).

``from matrack_rt.eval import ope_scores`` scores one sequence's boxes against its ground truth.
"""

from .metrics import (  # noqa: F401
    center_distances, dataset_scores, norm_precision_curve, ope_scores, overlap_ratio, precision_curve,
    success_curve,
)

__all__ = ["ope_scores", "dataset_scores", "overlap_ratio", "success_curve", "precision_curve",
           "norm_precision_curve", "center_distances"]
