"""DS-Net's slimmable actor: one network that runs at any of five width ratios (Tables A.8, A.9).

The width ratio r in :data:`RATIOS` is an input of the forward (there is no gater): every hidden
layer runs its first ``ceil(r * w)`` units (state) or channels (pixels) of its ``w``, reading only
the first ``ceil(r * w_in)`` of the layer before. The observation (and the task one-hot) going in
and the action's mean and log-std coming out are never slimmed. Two paths, as the soft-modular
actor's masks:

* one option for the whole batch (an ``int``; ``None`` = the full width): the acting path. Each
  layer runs on the leading slices of its weights, so the slimmed-off parts are not computed;
* one option per row (a ``(B,)`` integer tensor): the training path, where a minibatch mixes the
  widths its rows ran at. Every layer is computed at full width and the units beyond each row's
  width are zeroed, which is exactly that row's slimmed network (zero inputs contribute nothing);
  a batch whose rows share one option takes the acting path.

Normalisation ("batchnorm" in Table A.8; here after each layer's second conv, before its
activation and the layer's max-pool) is *switchable layer
normalisation*: per-sample statistics over the units (or channels x pixels) the width runs, and
per-width affine parameters. Per-sample statistics are the same at batch 1 (acting) and batch N
(training), so the network the actor runs is exactly the one SAC trained; batch normalisation
would act on running statistics of replayed states while training on minibatch statistics, and in
a minibatch that mixes five widths each width's share is a handful of rows (one row has no batch
statistics at all). Per-width scale and shift keep what switchable batchnorm gives slimmable
networks: each width normalises its own features its own way.

The acting network also carries the per-device latency bound of each width
(:class:`modec.policies.choices.ChoiceLatency`, buffers published with the weights).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.envs import STATE_DIM
from modec.errors import ConfigError
from modec.policies.choices import ChoiceLatency
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN

if TYPE_CHECKING:
    from modec.policies.dsnet.pixels import SlimmablePixelActor

RATIOS = (0.125, 0.25, 0.5, 0.75, 1.0)
"""The seed's width ratios, cheapest first: the options of DS-Net's latency table."""
FULL = len(RATIOS) - 1
EPS = 1e-5

Option = int | Tensor | None  # one width for the batch, one per row, or the full width


def slim(width: int, option: int) -> int:
    """Units of a ``width``-wide layer that width option ``option`` runs: ``ceil(r * width)``."""
    return math.ceil(RATIOS[option] * width)


def width_masks(width: int) -> Tensor:
    """(options, width) float: 1 on the units each option runs."""
    kept = torch.tensor([slim(width, o) for o in range(len(RATIOS))])
    return (torch.arange(width)[None, :] < kept[:, None]).float()


class SlimLinear(nn.Linear):
    """A fc layer whose input is ``fixed`` unslimmed features then ``slimmed`` slimmable ones,
    and whose output is slimmed unless ``slim_out`` is false (the action head)."""

    out_mask: Tensor  # a buffer (register_buffer), declared for the type checker

    def __init__(self, fixed: int, slimmed: int, out: int, slim_out: bool = True) -> None:
        super().__init__(fixed + slimmed, out)
        self.fixed, self.slimmed, self.slim_out = fixed, slimmed, slim_out
        self.register_buffer("out_mask", width_masks(out), persistent=False)

    def sizes(self, option: int) -> tuple[int, int]:
        """(inputs, outputs) it computes at ``option``."""
        n_in = self.fixed + (slim(self.slimmed, option) if self.slimmed else 0)
        return n_in, slim(self.out_features, option) if self.slim_out else self.out_features

    def run(self, x: Tensor, option: int) -> Tensor:
        n_in, n_out = self.sizes(option)
        return F.linear(x, self.weight[:n_out, :n_in], self.bias[:n_out])

    def run_rows(self, x: Tensor, options: Tensor) -> Tensor:
        y = F.linear(x, self.weight, self.bias)
        return y * self.out_mask[options] if self.slim_out else y


class SwitchableNorm(nn.Module):
    """Layer normalisation over the units a width runs, with one scale and shift per width.

    ``spatial``: the input is (B, C, H, W) and the statistics run over C x H x W (one group).
    """

    mask: Tensor  # a buffer (register_buffer), declared for the type checker

    def __init__(self, width: int, spatial: bool = False) -> None:
        super().__init__()
        self.spatial = spatial
        self.weight = nn.Parameter(torch.ones(len(RATIOS), width))
        self.bias = nn.Parameter(torch.zeros(len(RATIOS), width))
        self.register_buffer("mask", width_masks(width), persistent=False)

    def run(self, x: Tensor, option: int) -> Tensor:
        k = x.shape[1]
        weight, bias = self.weight[option, :k], self.bias[option, :k]
        if self.spatial:
            return F.group_norm(x, 1, weight, bias, EPS)
        return F.layer_norm(x, (k,), weight, bias, EPS)

    def run_rows(self, x: Tensor, options: Tensor) -> Tensor:
        view = (x.shape[0], -1, 1, 1) if self.spatial else (x.shape[0], -1)
        mask = self.mask[options].reshape(view)
        dims = tuple(range(1, x.dim()))
        count = mask.sum(dims, keepdim=True) * (x[0, 0].numel())  # active units x pixels per row
        mean = (x * mask).sum(dims, keepdim=True) / count
        var = ((x - mean).square() * mask).sum(dims, keepdim=True) / count
        y = (x - mean) * torch.rsqrt(var + EPS)
        return (y * self.weight[options].reshape(view) + self.bias[options].reshape(view)) * mask


def activation(name: str):
    return F.silu if name == "swish" else F.relu


def head_outputs(raw: Tensor) -> tuple[Tensor, Tensor]:
    mean, log_std = raw.chunk(2, dim=-1)
    return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)


def per_batch(option: Option) -> int | None:
    """The one option of a whole batch (None if its rows differ): ``None`` is the full width."""
    if option is None:
        return FULL
    if isinstance(option, int):
        return option
    if option.dim() == 0:
        return int(option)
    low, high = torch.aminmax(option)
    return int(low) if int(low) == int(high) else None


def runner(option: Option):
    """``run(part, x)``: a slim part on ``x`` at ``option``, by the acting or the training path."""
    shared = per_batch(option)
    if shared is not None:
        return lambda part, x: part.run(x, shared)
    rows = torch.as_tensor(option).long()  # a replayed int8 column would index as a mask
    return lambda part, x: part.run_rows(x, rows)


class SlimmableActor(nn.Module):
    """DS-Net's actor on the state: ``forward(obs, option) -> (mean, log_std)``.

    Table A.8's topology as fc layers over state + task one-hot: encoder, layer 1 (two fc, norm),
    layer 2 (two fc, norm), the fc layers, then the action's mean and log-std.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: DSNetConfig, state_dim: int = STATE_DIM) -> None:
        super().__init__()
        if obs_dim <= state_dim:
            raise ValueError(f"obs_dim {obs_dim} must be {state_dim} state dims plus a task one-hot")
        self.config = config
        c1, c2 = config.block_widths
        widths = [config.encoder_width, c1, c1, c2, c2, *config.fc_widths]
        self.layers = nn.ModuleList([SlimLinear(obs_dim, 0, widths[0])])
        self.layers.extend(SlimLinear(0, w_in, w_out) for w_in, w_out in zip(widths[:-1], widths[1:], strict=True))
        # "batchnorm" closes each of the two blocks (after its second layer)
        self.norms = nn.ModuleDict({"2": SwitchableNorm(c1), "4": SwitchableNorm(c2)})
        self.head = SlimLinear(0, widths[-1], 2 * action_dim, slim_out=False)
        self.act = activation(config.activation)
        self.latency = ChoiceLatency(len(RATIOS))

    def forward(self, obs: Tensor, option: Option = None) -> tuple[Tensor, Tensor]:
        run = runner(option)
        x = obs.float()
        for i, layer in enumerate(self.layers):
            x = run(layer, x)
            if str(i) in self.norms:
                x = run(self.norms[str(i)], x)
            x = self.act(x)
        return head_outputs(run(self.head, x))


def make_actor(env: Any, config: DSNetConfig, image_size: int) -> SlimmableActor | SlimmablePixelActor:
    """DS-Net's actor for ``env`` (a :class:`modec.policies.EnvSpec`): fc layers on the state, the
    conv network on pixels (:mod:`modec.policies.dsnet.pixels`) at ``image_size``."""
    if env.pixels:
        from modec.policies.dsnet.pixels import SlimmablePixelActor

        if image_size != env.image_size:
            raise ConfigError(
                f"net.image_size = {image_size} differs from the frames' {env.image_size} px: "
                f"set --net.image-size {env.image_size}"
            )
        return SlimmablePixelActor(env.n_tasks, env.action_dim, config, image_size)
    return SlimmableActor(env.obs_dim, env.action_dim, config, state_dim=env.state_dim)


__all__ = [
    "FULL",
    "RATIOS",
    "SlimLinear",
    "SlimmableActor",
    "SwitchableNorm",
    "activation",
    "head_outputs",
    "make_actor",
    "runner",
    "slim",
    "width_masks",
]
