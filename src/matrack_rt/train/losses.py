"""MATrack's training losses (paper Sec. III-E): 2 * softmax CE on the score map + 2 * SIoU."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def gaussian_target(box: torch.Tensor, feat: int, sigma_factor: float = 0.25) -> torch.Tensor:
    """(B, 4) normalized cx, cy, w, h -> (B, F*F) Gaussian centre target summing to 1.

    Interpretation: sigma (in cells) = sigma_factor * sqrt(w*h) * F, at least 0.5 cell."""
    idx = torch.arange(feat, dtype=box.dtype, device=box.device) + 0.5
    cx, cy = box[:, 0:1] * feat, box[:, 1:2] * feat
    sigma = (sigma_factor * torch.sqrt(box[:, 2:3] * box[:, 3:4]) * feat).clamp(min=0.5)
    gx = torch.exp(-((idx[None] - cx) ** 2) / (2 * sigma ** 2))
    gy = torch.exp(-((idx[None] - cy) ** 2) / (2 * sigma ** 2))
    g = (gy[:, :, None] * gx[:, None, :]).flatten(1)
    return g / g.sum(1, keepdim=True)


def score_ce(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Softmax cross-entropy over score-map positions against a soft target, per sample (B,)."""
    return -(target * F.log_softmax(logits.flatten(1), dim=1)).sum(1)


def score_distill_kl(student_logits: torch.Tensor, teacher_logits: torch.Tensor, temperature: float = 1.0
                     ) -> torch.Tensor:
    """KL(teacher || student) of the two softmaxes over score-map positions at ``temperature``, times
    temperature squared (Hinton et al.: the gradient's scale then does not depend on it), per sample (B,).

    Ours (not the paper's): a student trained against a teacher's score maps, as MixFormerV2 distils its
    light trackers, learns where the teacher puts mass on distractors as well as on the target."""
    t = float(temperature)
    log_p_student = F.log_softmax(student_logits.flatten(1) / t, dim=1)
    log_p_teacher = F.log_softmax(teacher_logits.flatten(1) / t, dim=1)
    return (log_p_teacher.exp() * (log_p_teacher - log_p_student)).sum(1) * t * t


def presence_loss(logits: torch.Tensor, box: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Mean binary CE of the score logit the runtime thresholds (its sigmoid is the score): 1 at the true
    centre cell where the target is visible, 0 at the highest cell where it is not.

    Args: ``logits`` (B, 1, F, F); ``box`` (B, 4) normalized cx, cy, w, h (read only where visible);
    ``visible`` (B,) 1 / 0.

    Interpretation (ours): the softmax CE over positions fixes only the logits' differences, so the level
    that the lost-target threshold compares with is left untrained; this term sets it, as a detector's
    objectness does, and reads the same cell as :func:`boxes_at_center` for the positive."""
    b, _, f, _ = logits.shape
    flat = logits.flatten(1)
    ix = (box[:, 0] * f).long().clamp(0, f - 1)
    iy = (box[:, 1] * f).long().clamp(0, f - 1)
    at_centre = flat[torch.arange(b, device=flat.device), iy * f + ix]
    vis = visible > 0
    pick = torch.where(vis, at_centre, flat.max(1).values)
    return F.binary_cross_entropy_with_logits(pick, vis.to(pick.dtype))


def boxes_at_center(box: torch.Tensor, size_map: torch.Tensor, offset_map: torch.Tensor) -> torch.Tensor:
    """Predicted (cx, cy, w, h) read at the ground-truth centre cell (CenterNet-style regression).

    Interpretation: the paper does not say where the box is read during training; reading it at the
    true centre trains size and offset where the peak should be from the first step."""
    b, _, f, _ = size_map.shape
    ix = (box[:, 0] * f).long().clamp(0, f - 1)
    iy = (box[:, 1] * f).long().clamp(0, f - 1)
    ar = torch.arange(b, device=box.device)
    off = offset_map[ar, :, iy, ix]
    size = size_map[ar, :, iy, ix]
    return torch.stack([(ix + off[:, 0]) / f, (iy + off[:, 1]) / f, size[:, 0], size[:, 1]], 1)


def siou_loss(pred: torch.Tensor, target: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """SIoU loss (Gevorgyan 2022) of (B, 4) cx, cy, w, h boxes: 1 - IoU + (distance + shape) / 2."""
    p1, p2 = pred[:, :2] - pred[:, 2:] / 2, pred[:, :2] + pred[:, 2:] / 2
    t1, t2 = target[:, :2] - target[:, 2:] / 2, target[:, :2] + target[:, 2:] / 2
    inter = (torch.min(p2, t2) - torch.max(p1, t1)).clamp(min=0).prod(1)
    union = pred[:, 2:].prod(1) + target[:, 2:].prod(1) - inter + eps
    iou = inter / union
    enclose = (torch.max(p2, t2) - torch.min(p1, t1)).clamp(min=eps)
    d = target[:, :2] - pred[:, :2]
    sigma = torch.sqrt((d ** 2).sum(1)) + eps
    sin_a = d[:, 0].abs() / sigma
    sin_b = d[:, 1].abs() / sigma
    sin_alpha = torch.where(sin_a > math.sqrt(2) / 2, sin_b, sin_a)
    angle = torch.cos(torch.arcsin(sin_alpha.clamp(-1, 1)) * 2 - math.pi / 2)
    rho = (d / enclose) ** 2
    gamma = angle - 2
    distance = 2 - torch.exp(gamma * rho[:, 0]) - torch.exp(gamma * rho[:, 1])
    wp, hp, wt, ht = pred[:, 2], pred[:, 3], target[:, 2], target[:, 3]
    om_w = (wp - wt).abs() / torch.max(wp, wt).clamp(min=eps)
    om_h = (hp - ht).abs() / torch.max(hp, ht).clamp(min=eps)
    shape = (1 - torch.exp(-om_w)) ** 4 + (1 - torch.exp(-om_h)) ** 4
    return 1 - iou + (distance + shape) / 2


def box_iou_cxcywh(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a1, a2 = a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2
    b1, b2 = b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2
    inter = (torch.min(a2, b2) - torch.max(a1, b1)).clamp(min=0).prod(1)
    return inter / (a[:, 2:].prod(1) + b[:, 2:].prod(1) - inter + 1e-7)


def decode_argmax(score: torch.Tensor, size_map: torch.Tensor, offset_map: torch.Tensor) -> torch.Tensor:
    """(B, 4) cx, cy, w, h at the peak of each score map (as the runtime decodes, without window)."""
    b, _, f, _ = score.shape
    idx = score.flatten(1).argmax(1)
    iy, ix = idx // f, idx % f
    ar = torch.arange(b, device=score.device)
    off, size = offset_map[ar, :, iy, ix], size_map[ar, :, iy, ix]
    return torch.stack([(ix + off[:, 0]) / f, (iy + off[:, 1]) / f, size[:, 0], size[:, 1]], 1)
