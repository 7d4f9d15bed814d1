"""Token embeddings: the paper's overlapped patch conv, and an ImageNet-pretrained CNN stem.

Both produce the O-ViT's two grids from one feature map: even cells are the ordinary 16x16 patches,
odd cells the O-patches shifted by 8 px (OTETrack), so the MHB, blocks, head and NTC do not change.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import WeightsError
from ..weights import verify_weights

# MobileNetV2 blocks 0..6 end at output stride 8 with 32 channels (torchvision's ``features[:7]``).
MOBILENET_V2_STRIDE8_BLOCKS = 7
MOBILENET_V2_STRIDE8_CHANNELS = 32
# (expansion t, out channels c, repeats n, first stride s) of MobileNetV2's first three stages.
_MOBILENET_V2_STAGES = ((1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2))


def _conv_bn_relu6(cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
        nn.BatchNorm2d(cout), nn.ReLU6(inplace=True),
    )


class InvertedResidual(nn.Module):
    """MobileNetV2's block, module for module as torchvision builds it, so its ImageNet
    state_dict keys (``features.N.conv.K.*``) load unchanged."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int) -> None:
        super().__init__()
        hidden = cin * expand
        layers: list[nn.Module] = [] if expand == 1 else [_conv_bn_relu6(cin, hidden, 1)]
        layers += [_conv_bn_relu6(hidden, hidden, 3, stride, groups=hidden),
                   nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout)]
        self.conv = nn.Sequential(*layers)
        self.use_residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv(x) if self.use_residual else self.conv(x)


def mobilenet_v2_stride8() -> nn.Sequential:
    """MobileNetV2 ``features[:7]`` (stride 8, 32 channels), torchvision's module layout.

    Written out because PyPI's torchvision wheels link CUDA torch and do not import beside the CPU
    torch wheel this project pins; the layout is checked against the ImageNet file's keys on load.
    """
    blocks: list[nn.Module] = [_conv_bn_relu6(3, 32, 3, 2)]
    cin = 32
    for t, c, n, s in _MOBILENET_V2_STAGES:
        for i in range(n):
            blocks.append(InvertedResidual(cin, c, s if i == 0 else 1, t))
            cin = c
    return nn.Sequential(*blocks)


def overlapped_conv_tokens(x: torch.Tensor, conv: nn.Conv2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Ordinary (even cells) and overlapped (odd cells) tokens (B, N, C) of ``conv(x)``'s grid,
    without computing the cells neither uses.

    The even cells of an unpadded conv with stride s are the same conv at stride 2s; the odd cells
    are that conv on ``x`` shifted by s pixels. Two strided convs compute the kept half of the grid
    (about half of the proj conv's multiply-adds) and replace the four strided Slices of the export.
    """
    s = conv.stride[0]
    if conv.padding != (0, 0) or conv.stride != (s, s) or conv.dilation != (1, 1) or conv.groups != 1:
        raise ValueError("overlapped_conv_tokens needs an unpadded, undilated, ungrouped square-stride conv")
    ordinary = F.conv2d(x, conv.weight, conv.bias, stride=2 * s)
    overlapped = F.conv2d(x[:, :, s:, s:], conv.weight, conv.bias, stride=2 * s)
    return ordinary.flatten(2).transpose(1, 2), overlapped.flatten(2).transpose(1, 2)


class OverlappedPatchEmbed(nn.Module):
    """One Conv2d(3, C, 16, stride 8): 256 px -> 31x31 -> 16x16 + 15x15 (the paper's O-ViT)."""

    def __init__(self, dim: int, patch: int = 16, stride: int = 8) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride)

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return overlapped_conv_tokens(img, self.proj)


class MobileNetV2Stem(nn.Module):
    """ImageNet MobileNetV2 to stride 8, then Conv2d(32, C, 2, stride 1) (ours, not the paper's).

    A 2x2 cell of the stride-8 map spans 16 px with an 8 px step, so the (S/8 - 1)^2 grid splits
    into ordinary patches and O-patches exactly as the 16/8 patch conv does (128 px -> 15x15 ->
    8x8 + 7x7). The stride-8 stage is kept (not a dilated stride-16 stage): it is cheap, and on
    real night footage its ImageNet features held up better than deeper ones (a
    training-free measurement: 0.50 vs 0.26 AUC on darkened dev sequences).

    BatchNorm stays in eval mode (frozen running statistics, as SiamRPN++ freezes its backbone's):
    tracking batches are small and correlated, and ImageNet statistics carry the pretraining.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.body = mobilenet_v2_stride8()
        self.proj = nn.Conv2d(MOBILENET_V2_STRIDE8_CHANNELS, dim, 2, 1)

    def train(self, mode: bool = True) -> MobileNetV2Stem:
        super().train(mode)
        for m in self.body.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def forward(self, img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return overlapped_conv_tokens(self.body(img), self.proj)

    def load_imagenet(self, path: str | Path) -> int:
        """Load torchvision MobileNetV2 ImageNet weights (sha256-checked) into the body.

        Returns the number of tensors loaded; raises WeightsError for a wrong or unreadable file.
        """
        path = verify_weights(path, "mobilenet_v2")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for corrupt files
            raise WeightsError(f"cannot read {path}: {exc}") from exc
        return self.load_torchvision_state(state, str(path))

    def load_torchvision_state(self, state: dict, origin: str = "state_dict") -> int:
        """Copy ``features.0..6.*`` of a torchvision MobileNetV2 state_dict into the body (strict)."""
        if not isinstance(state, dict):
            raise WeightsError(f"{origin}: expected a state_dict, got {type(state).__name__}")
        prefix = "features."
        body = {}
        for key, value in state.items():
            if key.startswith(prefix):
                idx, rest = key[len(prefix):].split(".", 1)
                if int(idx) < MOBILENET_V2_STRIDE8_BLOCKS:
                    body[f"{idx}.{rest}"] = value
        missing, unexpected = self.body.load_state_dict(body, strict=False)
        if missing or unexpected:
            raise WeightsError(f"{origin}: keys do not match torchvision MobileNetV2 "
                               f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        return len(body)


def build_stem(stem: str, dim: int, patch: int, stride: int) -> nn.Module:
    if stem == "patch":
        return OverlappedPatchEmbed(dim, patch, stride)
    if stem == "mobilenet_v2":
        return MobileNetV2Stem(dim)
    raise ValueError(f"unknown stem {stem!r}")
