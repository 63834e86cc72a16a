"""The pixel configuration (``--obs pixels``): Table A.2's "otherwise" column as conv networks.

A pixel observation is one uint8 vector: the RGB frame (3 x S x S, channel first, rows top to
bottom) followed by the task one-hot (0 or 1), so it travels and replays like a state one.
:class:`PixelModularActor` has exactly the units :mod:`modec.emulation.twins` charges (state
encoder [6x6, 2, 64]; routing maxpool 2, [6x6, 2, 16], [6x6, 2, 128], 128-d fc times the task
embedding, 128-d fc, 52-d fc; modular layer l = maxpool 2 then [3x3, 1, C_l] per module; head
256-d fc x 2), with the same masks as the state network: unselected modules are not computed on
the acting path, and per-row masks on the training path. The critic is Table A.2's (maxpool 4,
[6x6, 2, 64], maxpool 2, [6x6, 2, 128], average pool, 256-d fc x 2), one per Q.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN
from modec.topology import ModularNetConfig


def split(obs: Tensor, image_size: int) -> tuple[Tensor, Tensor]:
    """A pixel observation batch (B, 3*S*S + n) -> image (B, 3, S, S) in [0, 1], task one-hot (B, n)."""
    pixels = 3 * image_size * image_size
    image = obs[:, :pixels].float().div(255.0).reshape(-1, 3, image_size, image_size)
    return image, obs[:, pixels:].float()


def conv6(c_in: int, c_out: int) -> nn.Conv2d:
    return nn.Conv2d(c_in, c_out, 6, stride=2, padding=2)  # halves the map exactly


class PixelModularActor(nn.Module):
    """``forward(obs, mask) -> (mean, log_std)`` on pixels; masks as :class:`SoftModularActor`'s."""

    def __init__(self, n_tasks: int, action_dim: int, config: ModularNetConfig) -> None:
        super().__init__()
        self.config = config
        m, rh, widths = config.modules, config.routing_hidden, config.layer_widths
        self.state_encoder = conv6(3, config.encoder_width)
        self.task_encoder = nn.Linear(n_tasks, rh)
        convs, c_in = [], config.encoder_width
        for channels in config.routing_channels:
            convs += [conv6(c_in, channels), nn.SiLU()]
            c_in = channels
        self.routing_convs = nn.Sequential(nn.MaxPool2d(2), *convs, nn.Flatten())
        size = config.image_size // 2 // 2 // 2 ** len(config.routing_channels)
        self.routing_trunk = nn.Sequential(nn.Linear(c_in * size * size, rh), nn.SiLU())
        self.routing = nn.Sequential(nn.Linear(rh, rh), nn.SiLU(), nn.Linear(rh, config.routing_outputs))
        sizes = [config.encoder_width, *widths]
        self.module_weight = nn.ParameterList(
            [nn.Parameter(torch.empty(m, c_out, c_in, 3, 3)) for c_in, c_out in zip(sizes[:-1], sizes[1:], strict=True)]
        )
        self.module_bias = nn.ParameterList([nn.Parameter(torch.zeros(m, w)) for w in widths])
        for weight in self.module_weight:
            for i in range(m):
                nn.init.kaiming_uniform_(weight.data[i], a=5**0.5)
        final = config.image_size // 2 // 2**config.layers
        head: list[nn.Module] = []
        width = widths[-1] * max(1, final) ** 2
        for out in config.head_hidden:
            head += [nn.Linear(width, out), nn.SiLU()]
            width = out
        self.head = nn.Sequential(*head, nn.Linear(width, 2 * action_dim))

    def full_mask(self) -> Tensor:
        return torch.ones(self.config.layers, self.config.modules, dtype=torch.bool)

    def _run_modules(self, layer: int, x: Tensor, which: Tensor | slice) -> Tensor:
        """Modules ``which`` of ``layer`` on their inputs ``x`` (B, k, C, H, W) -> (B, k, C', H/2, W/2)."""
        batch, k = x.shape[:2]
        x = F.max_pool2d(x.flatten(0, 1), 2)
        weight, bias = self.module_weight[layer][which], self.module_bias[layer][which]
        out = F.conv2d(x.reshape(batch, -1, *x.shape[-2:]), weight.flatten(0, 1), bias.flatten(), padding=1, groups=k)
        return F.silu(out.reshape(batch, k, -1, *out.shape[-2:]))

    def forward(self, obs: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        cfg = self.config
        image, onehot = split(obs, cfg.image_size)
        state = F.silu(self.state_encoder(image))  # (B, C_enc, S/2, S/2)
        task = F.silu(self.task_encoder(onehot))
        logits = self.routing(self.routing_trunk(self.routing_convs(state)) * task)
        batch, m = obs.shape[0], cfg.modules
        if mask is not None and not bool(mask.any(dim=-1).all()):
            raise ValueError("every modular layer needs at least one selected module")
        if mask is not None and mask.dim() == 3 and len(mask) == 1:
            mask = mask[0]  # one row's mask is the batch's: only its modules are computed
        rows = mask if mask is not None and mask.dim() == 3 else None
        between = logits[:, :-m].reshape(batch, cfg.layers - 1, m, m)
        final = logits[:, -m:]

        def selected(layer: int) -> Tensor | slice:
            return slice(None) if mask is None or rows is not None else mask[layer].nonzero().squeeze(1)

        active = selected(0)
        k0 = m if isinstance(active, slice) else len(active)
        out = self._run_modules(0, state.unsqueeze(1).expand(-1, k0, -1, -1, -1), active)
        for layer in range(1, cfg.layers):
            nxt = selected(layer)
            route = between[:, layer - 1]
            if rows is not None:  # each row its own mask: every module computed, unselected ones unrouted
                route = route.masked_fill(~rows[:, None, layer - 1], -torch.inf)
            else:
                route = route[:, nxt][:, :, active]
            mixed = torch.einsum("bjk,bkchw->bjchw", torch.softmax(route, dim=-1), out)
            out = self._run_modules(layer, mixed, nxt)
            active = nxt
        last = final if rows is None else final.masked_fill(~rows[:, -1], -torch.inf)
        if rows is None and not isinstance(active, slice):
            last = final[:, active]
        features = torch.einsum("bk,bkchw->bchw", torch.softmax(last, dim=-1), out).flatten(1)
        mean, log_std = self.head(features).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std


class PixelExtractor(nn.Module):
    """Table A.3's feature extractor on the frame (maxpool 4, [6x6, 2, 64], maxpool 2, [6x6, 2, 128],
    average pool), joined with the task one-hot by a fc to ``out`` features."""

    def __init__(self, n_tasks: int, image_size: int, out: int = 128) -> None:
        super().__init__()
        self.image_size = image_size
        self.convs = nn.Sequential(
            nn.MaxPool2d(4),
            conv6(3, 64),
            nn.SiLU(),
            nn.MaxPool2d(2),
            conv6(64, 128),
            nn.SiLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.join = nn.Sequential(nn.Linear(128 + n_tasks, out), nn.SiLU())

    def forward(self, obs: Tensor) -> Tensor:
        image, onehot = split(obs, self.image_size)
        return self.join(torch.cat([self.convs(image), onehot], 1))


class PixelTwinCritic(nn.Module):
    """Two Q-networks on pixels: Table A.2's critic trunk each, then the action, 256-d fc x 2."""

    def __init__(self, n_tasks: int, image_size: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()

        def q() -> nn.ModuleDict:
            layers: list[nn.Module] = []
            width = 128 + n_tasks + action_dim
            for out in hidden:
                layers += [nn.Linear(width, out), nn.ReLU()]
                width = out
            return nn.ModuleDict(
                {
                    "trunk": PixelExtractor(n_tasks, image_size, 128).convs,
                    "head": nn.Sequential(*layers, nn.Linear(width, 1)),
                }
            )

        self.image_size = image_size
        self.q = nn.ModuleList([q(), q()])

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """Both Q-values, shape (2, batch)."""
        image, onehot = split(obs, self.image_size)
        return torch.stack(
            [
                net["head"](torch.cat([net["trunk"](image), onehot, action], 1)).squeeze(-1)
                for net in cast(Iterable[nn.ModuleDict], self.q)
            ]
        )
