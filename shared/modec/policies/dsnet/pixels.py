"""DS-Net's slimmable actor on pixels: Table A.8's conv network with the twins' exact shapes.

State encoder [6x6, 2, 256] on the RGB frame; layer 1 [3x3, 1, 256] x 2, normalisation, maxpool
2x2; layer 2 [3x3, 1, 512] x 2, normalisation, maxpool 2x2; average pool to 1 x 1 ("avgpool 5x5"
in the seed, whose maps are larger: at 64 px the map is 8 x 8 there); the task one-hot joins the
pooled features at the 512-d fc; 256-d fc x 2; the action's mean and log-std. Convolutions are
padded as the cost model's twins are (:mod:`modec.emulation.costs`): the 6x6 stride-2 one halves the map,
the 3x3 ones keep it. Widths, paths and normalisation as the state actor's
(:mod:`modec.policies.dsnet.networks`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.policies.choices import ChoiceLatency
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.dsnet.networks import (
    RATIOS,
    Option,
    SlimLinear,
    SwitchableNorm,
    activation,
    head_outputs,
    runner,
    slim,
    width_masks,
)
from modec.policies.pixels import split


class SlimConv2d(nn.Conv2d):
    """A convolution that runs its first ``ceil(r * c_out)`` filters on the first ``ceil(r * c_in)``
    input channels (all of them when ``slim_in`` is false: the RGB frame)."""

    out_mask: Tensor  # a buffer (register_buffer), declared for the type checker
    bias: Tensor  # never None: built with Conv2d's bias=True

    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int, padding: int, slim_in: bool = True) -> None:
        super().__init__(c_in, c_out, kernel, stride=stride, padding=padding)
        self.slim_in = slim_in
        self.register_buffer("out_mask", width_masks(c_out), persistent=False)

    def sizes(self, option: int) -> tuple[int, int]:
        n_in = slim(self.in_channels, option) if self.slim_in else self.in_channels
        return n_in, slim(self.out_channels, option)

    def run(self, x: Tensor, option: int) -> Tensor:
        n_in, n_out = self.sizes(option)
        return F.conv2d(x, self.weight[:n_out, :n_in], self.bias[:n_out], self.stride, self.padding)

    def run_rows(self, x: Tensor, options: Tensor) -> Tensor:
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding)
        return y * self.out_mask[options][:, :, None, None]


class SlimmablePixelActor(nn.Module):
    """``forward(obs, option) -> (mean, log_std)`` on a pixel observation (frame, then task one-hot)."""

    def __init__(self, n_tasks: int, action_dim: int, config: DSNetConfig, image_size: int) -> None:
        super().__init__()
        self.config, self.image_size = config, image_size
        enc, (c1, c2) = config.encoder_width, config.block_widths
        self.encoder = SlimConv2d(3, enc, 6, 2, 2, slim_in=False)
        self.blocks = nn.ModuleList(
            [
                nn.ModuleList(
                    [SlimConv2d(c_in, c, 3, 1, 1), SlimConv2d(c, c, 3, 1, 1), SwitchableNorm(c, spatial=True)]
                )
                for c_in, c in ((enc, c1), (c1, c2))
            ]
        )
        fcs = config.fc_widths
        self.fc = nn.ModuleList([SlimLinear(n_tasks, c2, fcs[0])])
        self.fc.extend(SlimLinear(0, w_in, w_out) for w_in, w_out in zip(fcs[:-1], fcs[1:], strict=True))
        self.head = SlimLinear(0, fcs[-1], 2 * action_dim, slim_out=False)
        self.act = activation(config.activation)
        self.latency = ChoiceLatency(len(RATIOS))

    def forward(self, obs: Tensor, option: Option = None) -> tuple[Tensor, Tensor]:
        run = runner(option)
        image, onehot = split(obs, self.image_size)
        x = self.act(run(self.encoder, image))
        for first, second, norm in cast(Iterable[nn.ModuleList], self.blocks):  # each block: conv, conv, norm
            x = self.act(run(first, x))
            x = self.act(run(norm, run(second, x)))
            x = F.max_pool2d(x, 2)
        x = x.mean((2, 3))  # average pool to 1 x 1
        x = torch.cat([onehot, x], 1)  # the task one-hot is never slimmed
        for layer in self.fc:
            x = self.act(run(layer, x))
        return head_outputs(run(self.head, x))


__all__ = ["SlimConv2d", "SlimmablePixelActor"]
