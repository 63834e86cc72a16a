"""The autoencoders' trunk (seed 002, section 4.1) and ResNet-18 / ResNet-50 backbones.

The trunk: four 4x4 stride-2 convolutions (each halves the frame), then three linear layers, ReLU
between; the decoder mirrors it (three linear layers, four 4x4 stride-2 transposed convolutions,
a sigmoid for pixels in [0, 1]). Frames enter as float (B, 3, S, S) in [0, 1].

The ResNets are He et al. 2016's (BasicBlock [2, 2, 2, 2] and Bottleneck [3, 4, 6, 3]), written
here and trained from scratch (nothing is downloaded), with ImageNet's stem (7x7 stride-2
convolution, 3x3 stride-2 max-pool): a 64 px frame leaves stage 4 at 2 x 2. SimCLR's CIFAR stem
(3x3 stride 1, no pool) would cost 16 times the arithmetic: ResNet-50 at 64 px about 5.2 GMAC a
frame against 0.33, more than this CPU can train on in the time the issue allows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
from torch import Tensor, nn


def conv_trunk(channels: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    c_in = 3
    for c_out in channels:
        layers += [nn.Conv2d(c_in, c_out, 4, stride=2, padding=1), nn.ReLU()]
        c_in = c_out
    return nn.Sequential(*layers)


class ConvEncoder(nn.Module):
    """(B, 3, S, S) -> (B, ``out``): the four convolutions, two hidden fc layers, the head fc."""

    def __init__(self, image_size: int, channels: Sequence[int], hidden: Sequence[int], out: int) -> None:
        super().__init__()
        self.convs = conv_trunk(channels)
        side = image_size // 16
        self.flat = channels[-1] * side * side
        self.fc = nn.Sequential(
            nn.Flatten(),
            nn.Linear(self.flat, hidden[0]),
            nn.ReLU(),
            nn.Linear(hidden[0], hidden[1]),
            nn.ReLU(),
        )
        self.head = nn.Linear(hidden[1], out)

    def features(self, x: Tensor) -> Tensor:
        """What comes before the head: (B, hidden[-1])."""
        return self.fc(self.convs(x))

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.features(x))


class ConvDecoder(nn.Module):
    """(B, latent) -> (B, 3, S, S) in [0, 1], the encoder's mirror."""

    def __init__(self, image_size: int, channels: Sequence[int], hidden: Sequence[int], latent: int) -> None:
        super().__init__()
        self.side = image_size // 16
        self.top = channels[-1]
        self.fc = nn.Sequential(
            nn.Linear(latent, hidden[1]),
            nn.ReLU(),
            nn.Linear(hidden[1], hidden[0]),
            nn.ReLU(),
            nn.Linear(hidden[0], self.top * self.side * self.side),
            nn.ReLU(),
        )
        layers: list[nn.Module] = []
        widths = [*reversed(channels), 3]
        for i, (c_in, c_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1))
            layers.append(nn.ReLU() if i < len(widths) - 2 else nn.Sigmoid())
        self.deconvs = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        return self.deconvs(self.fc(z).reshape(-1, self.top, self.side, self.side))


# --------------------------------------------------------------------------------- ResNets
class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, width: int, stride: int) -> None:
        super().__init__()
        out = width * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(c_in, width, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(),
            nn.Conv2d(width, out, 3, padding=1, bias=False),
            nn.BatchNorm2d(out),
        )
        self.shortcut = _shortcut(c_in, out, stride)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, width: int, stride: int) -> None:
        super().__init__()
        out = width * self.expansion
        self.body = nn.Sequential(
            nn.Conv2d(c_in, width, 1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(),
            nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(),
            nn.Conv2d(width, out, 1, bias=False),
            nn.BatchNorm2d(out),
        )
        self.shortcut = _shortcut(c_in, out, stride)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.body(x) + self.shortcut(x))


def _shortcut(c_in: int, c_out: int, stride: int) -> nn.Module:
    if stride == 1 and c_in == c_out:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out))


RESNETS: dict[str, tuple[type[BasicBlock] | type[Bottleneck], tuple[int, ...]]] = {
    "resnet18": (BasicBlock, (2, 2, 2, 2)),
    "resnet50": (Bottleneck, (3, 4, 6, 3)),
}


class ResNet(nn.Module):
    """``resnet18`` or ``resnet50`` without its classifier: (B, 3, S, S) -> (B, ``features``)."""

    def __init__(self, depth: str) -> None:
        super().__init__()
        block, counts = RESNETS[depth]
        self.stem = nn.Sequential(
            nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(64),
            nn.ReLU(),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages: list[BasicBlock | Bottleneck] = []
        c_in = 64
        for i, (width, count) in enumerate(zip((64, 128, 256, 512), counts, strict=True)):
            for j in range(count):
                stages.append(block(c_in, width, stride=2 if i > 0 and j == 0 else 1))
                c_in = width * block.expansion
        self.stages = nn.Sequential(*stages)
        self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.features = c_in
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
        for stage in stages:  # each residual branch starts at zero: every block begins as the identity
            last_norm = cast(nn.BatchNorm2d, stage.body[-1])  # a body ends in its BatchNorm2d
            nn.init.zeros_(last_norm.weight)  # (Goyal et al. 2017, arXiv 1706.02677, 5.1)

    def forward(self, x: Tensor) -> Tensor:
        return self.pool(self.stages(self.stem(x)))
