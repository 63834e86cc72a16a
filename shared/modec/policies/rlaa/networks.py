"""RL-AA's networks (Tables A.10, A.11), in a state and a pixel realisation of the same topology.

* :class:`LowLevelNetwork`: the four low-level policies as one nested network. A trunk of D layers
  (pixels: [6x6, 2, C_i] padded "same", Swish, maxpool 2; state: fc C_i, Swish) and one head per
  depth (pixels: average pool to 1 x 1, the task one-hot joined; then 128-d fc x 2 and the
  action's mean and log-std). Low-level policy i is the trunk cut after layer i with head i.
  ``forward(obs, depth)``: an int (the acting path) runs only trunk layers 1..i and head i; a
  (B,) tensor (the training path) gives each row its own depth, every layer computed once and each
  head only on its own rows.
* :class:`HighLevelActor`: Table A.10's high-level policy (pixels: maxpool 4, [6x6, 2, 64],
  maxpool 2, [6x6, 2, 128], average pool, the task one-hot joined; state: fc 64, 128), then
  256-d fc x 2 and one logit per depth. Besides the observation's features it reads
  :func:`depth_features`: each depth's latency bound on this device over the step's constraint,
  so it decides from the constraint on its device without ever reading the device profile.
* :class:`HighLevelCritic` (learner only): twin Q-heads (256-d fc x 2, one Q per depth) on the
  actor's feature extractor, which the critic loss trains (Table A.3's sharing, as MoDeC's).
* :class:`RLAANetwork`: what is published and acted with: low level, high-level actor and the
  per-device depth latency table (:class:`~modec.policies.choices.ChoiceLatency`, buffers).

A 2x2 pool of a 1 px map keeps it (the cost model's ``pool_out``): at 64 px the trunk's maps are
16, 4, 1 and 1 px after each layer's pool.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.policies.choices import ChoiceLatency
from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN
from modec.policies.pixels import split
from modec.policies.rlaa.config import RLAAConfig

RATIO_CAP = 4.0
"""Largest bound / constraint ratio the high-level policy sees (inf while a device is unfitted)."""


def depth_features(bounds_ms: Tensor, constraint_ms: Tensor) -> Tensor:
    """Each depth's latency bound over the step's constraint, in [0, RATIO_CAP]: (B, D), (B,) -> (B, D).

    Above 1 a depth is expected to miss; an unfitted device's bounds (inf) read as the cap, and no
    deadline (an infinite constraint) as 0.
    """
    ratio = bounds_ms / constraint_ms.unsqueeze(-1)
    return torch.nan_to_num(ratio, nan=RATIO_CAP, posinf=RATIO_CAP).clamp(0.0, RATIO_CAP)


def allowed_depths(bounds_ms: Tensor, constraint_ms: Tensor, fitted: Tensor) -> Tensor:
    """Depths the high-level policy may pick, (B, D) bool: those whose bound fits the constraint,
    the shallowest when none does, and every depth while the row's device is not fitted."""
    fits = bounds_ms <= constraint_ms.unsqueeze(-1)
    fits[:, 0] |= ~fits.any(-1)
    return fits | ~fitted.unsqueeze(-1)


def _pool(x: Tensor, window: int) -> Tensor:
    """Max-pool by ``window``; a map smaller than the window stays as it is (the cost model's pool_out)."""
    return F.max_pool2d(x, window) if x.shape[-1] >= window else x


class SameConv2d(nn.Conv2d):
    """A convolution padded "same" (the cost model's convs): stride s takes n px to ceil(n / s),
    even 1 px (which an unpadded or symmetric 6x6/2 convolution cannot take)."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 6, stride: int = 2) -> None:
        super().__init__(c_in, c_out, kernel, stride=stride)

    def forward(self, x: Tensor) -> Tensor:
        size, k, s = x.shape[-1], self.kernel_size[0], self.stride[0]
        total = max(0, (-(-size // s) - 1) * s + k - size)
        x = F.pad(x, (total // 2, total - total // 2, total // 2, total - total // 2))
        return F.conv2d(x, self.weight, self.bias, self.stride)


class _TrunkLayer(nn.Module):
    """One low-level trunk layer: [6x6, 2, C] + Swish + maxpool 2 on pixels, fc C + Swish on the state."""

    def __init__(self, c_in: int, c_out: int, pixels: bool) -> None:
        super().__init__()
        self.pixels = pixels
        self.op = SameConv2d(c_in, c_out) if pixels else nn.Linear(c_in, c_out)

    def forward(self, x: Tensor) -> Tensor:
        x = F.silu(self.op(x))
        return _pool(x, 2) if self.pixels else x


def _mlp(n_in: int, hidden: tuple[int, ...], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(n_in, width), nn.SiLU()]
        n_in = width
    return nn.Sequential(*layers, nn.Linear(n_in, n_out))


class _DepthHead(nn.Module):
    """Head of one depth: (pixels: average pool to 1 x 1, the task one-hot joined) fc x 2, mean and log-std."""

    def __init__(self, width: int, n_tasks: int, hidden: tuple[int, ...], action_dim: int, pixels: bool) -> None:
        super().__init__()
        self.pixels = pixels
        self.net = _mlp(width + (n_tasks if pixels else 0), hidden, 2 * action_dim)

    def forward(self, x: Tensor, task: Tensor | None) -> Tensor:
        if self.pixels:
            assert task is not None  # on pixels the task one-hot comes split from the frame
            x = torch.cat([x.mean((-2, -1)), task], 1)
        return self.net(x)


class LowLevelNetwork(nn.Module):
    """``forward(obs, depth) -> (mean, log_std)``; depth is 0-based (0: trunk layer 1 only)."""

    def __init__(self, env, config: RLAAConfig) -> None:
        super().__init__()
        self.pixels, self.image_size = env.pixels, env.image_size
        self.depths, self.action_dim = config.depths, env.action_dim
        c_in = 3 if env.pixels else env.obs_dim
        layers, heads = [], []
        for width in config.trunk_widths:
            layers.append(_TrunkLayer(c_in, width, env.pixels))
            heads.append(_DepthHead(width, env.n_tasks, config.head_hidden, env.action_dim, env.pixels))
            c_in = width
        self.trunk, self.heads = nn.ModuleList(layers), nn.ModuleList(heads)

    def _inputs(self, obs: Tensor) -> tuple[Tensor, Tensor | None]:
        return split(obs, self.image_size) if self.pixels else (obs, None)

    def forward(self, obs: Tensor, depth: Tensor | int | None = None) -> tuple[Tensor, Tensor]:
        x, task = self._inputs(obs)
        if depth is None or not isinstance(depth, Tensor) or depth.dim() == 0:
            d = self.depths - 1 if depth is None else int(depth)
            if not 0 <= d < self.depths:
                raise ValueError(f"depth {d} is not one of 0..{self.depths - 1}")
            for layer in self.trunk[: d + 1]:  # deeper layers and other heads are not computed
                x = layer(x)
            return _squash(self.heads[d](x, task))
        return _squash(self._per_row(x, task, depth.long()))

    def _per_row(self, x: Tensor, task: Tensor | None, depth: Tensor) -> Tensor:
        """Each row through its own depth: layers up to the deepest row's, each head on its rows."""
        if depth.shape != (x.shape[0],):
            raise ValueError(f"depth has shape {tuple(depth.shape)}, expected ({x.shape[0]},)")
        if bool((depth < 0).any()) or bool((depth >= self.depths).any()):
            raise ValueError(f"depths must be in 0..{self.depths - 1}")
        out = x.new_zeros(len(depth), 2 * self.action_dim, dtype=torch.float32)  # every head's mean and log-std
        for d in range(int(depth.max()) + 1):
            x = self.trunk[d](x)
            rows = (depth == d).nonzero().squeeze(1)
            if len(rows):
                out = out.index_copy(0, rows, self.heads[d](x[rows], None if task is None else task[rows]))
        return out


def _squash(raw: Tensor) -> tuple[Tensor, Tensor]:
    mean, log_std = raw.chunk(2, dim=-1)
    return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)


class HighLevelExtractor(nn.Module):
    """Table A.10's high-level feature extractor: ``obs -> (B, out_dim)``."""

    def __init__(self, env, widths: tuple[int, int]) -> None:
        super().__init__()
        self.pixels, self.image_size = env.pixels, env.image_size
        first, second = widths
        if env.pixels:
            self.conv1, self.conv2 = SameConv2d(3, first), SameConv2d(first, second)
            self.out_dim = second + env.n_tasks
        else:
            self.fc = nn.Sequential(nn.Linear(env.obs_dim, first), nn.SiLU(), nn.Linear(first, second), nn.SiLU())
            self.out_dim = second

    def forward(self, obs: Tensor) -> Tensor:
        if not self.pixels:
            return self.fc(obs)
        image, task = split(obs, self.image_size)
        x = F.silu(self.conv1(_pool(image, 4)))
        x = F.silu(self.conv2(_pool(x, 2)))
        return torch.cat([x.mean((-2, -1)), task], 1)  # "avgpool 5x5": to 1 x 1 whatever the size


class HighLevelActor(nn.Module):
    """The high-level policy on the device: ``forward(obs, depth_features) -> (B, D)`` logits."""

    def __init__(self, env, config: RLAAConfig) -> None:
        super().__init__()
        self.extractor = HighLevelExtractor(env, config.high_extractor)
        self.actor = _mlp(self.extractor.out_dim + config.depths, config.high_hidden, config.depths)

    def forward(self, obs: Tensor, features: Tensor) -> Tensor:
        return self.actor(torch.cat([self.extractor(obs), features], 1))


class HighLevelCritic(nn.Module):
    """Twin Q-heads over the depths, on (extracted observation, depth features): ``-> (2, B, D)``."""

    def __init__(self, in_dim: int, config: RLAAConfig) -> None:
        super().__init__()
        self.q = nn.ModuleList([_mlp(in_dim + config.depths, config.high_hidden, config.depths) for _ in range(2)])

    def forward(self, extracted: Tensor, features: Tensor) -> Tensor:
        x = torch.cat([extracted, features], 1)
        return torch.stack([q(x) for q in self.q])


class RLAANetwork(nn.Module):
    """What the learner publishes and an actor runs: low level, high-level actor, latency table."""

    def __init__(self, env, config: RLAAConfig) -> None:
        super().__init__()
        self.low = LowLevelNetwork(env, config)
        self.high = HighLevelActor(env, config)
        self.latency = ChoiceLatency(config.depths)

    def forward(self, obs: Tensor, depth: Tensor | int | None = None) -> tuple[Tensor, Tensor]:
        return self.low(obs, depth)


__all__ = [
    "RATIO_CAP",
    "HighLevelActor",
    "HighLevelCritic",
    "HighLevelExtractor",
    "LowLevelNetwork",
    "RLAANetwork",
    "SameConv2d",
    "allowed_depths",
    "depth_features",
]
