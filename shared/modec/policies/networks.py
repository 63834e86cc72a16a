"""Soft-modular base network (docs/design.md, "MoDeC, as we implement it"), state configuration.

L layers x M modules. A state encoder and a task encoder feed a routing network that emits the
routing weights between consecutive layers' modules and over the last layer's modules
((L-1) x M x M + M logits: 52 for 4 x 4, as in the seed's Table A.2). A module mask says which
modules run: masked modules are not computed, and the routing weights renormalise over the
modules that are selected.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.envs import STATE_DIM
from modec.topology import ModularNetConfig

if TYPE_CHECKING:
    from modec.policies.pixels import PixelModularActor

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class SoftModularActor(nn.Module):
    """The actor: ``forward(obs, mask) -> (mean, log_std)`` of a tanh-Gaussian policy.

    ``obs`` is the ``state_dim`` state (Meta-World's 39, or an encoder's latent) followed by the
    task one-hot. ``mask`` is None (the full network),
    a bool (L, M) tensor shared by every row (unselected modules are not computed: the acting
    path), or a bool (B, L, M) tensor, one mask per row (the training path: every module is
    computed and the unselected ones get zero routing weight, so each row's output and gradients
    are those of its own masked network; a (1, L, M) mask is the shared one).
    """

    def __init__(
        self, obs_dim: int, action_dim: int, config: ModularNetConfig | None = None, state_dim: int = STATE_DIM
    ) -> None:
        super().__init__()
        self.config = config = config or ModularNetConfig()
        self.state_dim = state_dim
        n_tasks = obs_dim - state_dim
        if n_tasks < 1:
            raise ValueError(f"obs_dim {obs_dim} must be {state_dim} state dims plus a task one-hot")
        m, rh = config.modules, config.routing_hidden
        self.state_encoder = nn.Linear(state_dim, config.encoder_width)
        self.task_encoder = nn.Linear(n_tasks, rh)
        # on the state, one fc stands in for the pixel routing network's convs (routing_channels):
        # each added layer would cost the batch-1 forward more than it computes
        self.routing_trunk = nn.Sequential(nn.Linear(config.encoder_width, rh), nn.SiLU())
        self.routing = nn.Sequential(nn.Linear(rh, rh), nn.SiLU(), nn.Linear(rh, config.routing_outputs))
        # Module weights of a layer stacked on a leading module axis: (M, in, out).
        sizes = [config.encoder_width, *config.layer_widths]
        self.module_weight = nn.ParameterList(
            [
                nn.Parameter(torch.empty(m, fan_in, fan_out))
                for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True)
            ]
        )
        self.module_bias = nn.ParameterList([nn.Parameter(torch.zeros(m, w)) for w in config.layer_widths])
        for weight in self.module_weight:
            for i in range(m):
                nn.init.kaiming_uniform_(weight.data[i].T, a=5**0.5)
        head: list[nn.Module] = []
        width = config.layer_widths[-1]
        for out in config.head_hidden:
            head += [nn.Linear(width, out), nn.SiLU()]
            width = out
        self.head = nn.Sequential(*head, nn.Linear(width, 2 * action_dim))

    def full_mask(self) -> Tensor:
        return torch.ones(self.config.layers, self.config.modules, dtype=torch.bool)

    def forward(self, obs: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        cfg = self.config
        state, logits = self.encode(obs)
        if mask is not None and not bool(mask.any(dim=-1).all()):
            raise ValueError("every modular layer needs at least one selected module")
        if mask is not None and mask.dim() == 3 and len(mask) == 1:
            mask = mask[0]  # one row's mask is the batch's: only its modules are computed
        if mask is not None and mask.dim() == 3:
            return self._head(self._per_row(state, logits, mask))

        def selected(layer: int) -> Tensor | slice:
            # the full network skips the gathers: a slice selects every module
            return slice(None) if mask is None else mask[layer].nonzero().squeeze(1)

        between = logits[:, : -cfg.modules].reshape(obs.shape[0], cfg.layers - 1, cfg.modules, cfg.modules)
        final = logits[:, -cfg.modules :]

        active = selected(0)
        # (B, k, h): every selected module of layer 1 reads the state embedding
        # per module (B, h) @ (k, h, d) -> (k, B, d): matmul is much cheaper than einsum at batch 1
        out = F.silu(torch.matmul(state, self.module_weight[0][active]).transpose(0, 1) + self.module_bias[0][active])
        for layer in range(1, cfg.layers):
            nxt = selected(layer)
            # routing from the selected modules of the previous layer into the selected ones here,
            # renormalised over the selected sources
            route = torch.softmax(between[:, layer - 1][:, nxt][:, :, active], dim=-1)  # (B, k', k)
            mixed = torch.bmm(route, out)  # (B, k', h)
            w, b = self.module_weight[layer][nxt], self.module_bias[layer][nxt]
            out = F.silu(torch.matmul(mixed.transpose(0, 1), w).transpose(0, 1) + b)
            active = nxt
        weights = torch.softmax(final[:, active], dim=-1).unsqueeze(1)  # (B, 1, k)
        return self._head(torch.bmm(weights, out).squeeze(1))

    def encode(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """The state embedding the first modules read, and the routing logits."""
        state = F.silu(self.state_encoder(obs[:, : self.state_dim]))
        task = F.silu(self.task_encoder(obs[:, self.state_dim :]))
        return state, self.routing(self.routing_trunk(state) * task)

    def _per_row(self, state: Tensor, logits: Tensor, mask: Tensor) -> Tensor:
        """Features of each row's own masked network; ``mask`` is (B, L, M)."""
        cfg = self.config
        batch = state.shape[0]
        if mask.shape != (batch, cfg.layers, cfg.modules):
            raise ValueError(f"mask has shape {tuple(mask.shape)}, expected {(batch, cfg.layers, cfg.modules)}")
        between = logits[:, : -cfg.modules].reshape(batch, cfg.layers - 1, cfg.modules, cfg.modules)
        final = logits[:, -cfg.modules :]
        out = F.silu(torch.matmul(state, self.module_weight[0]).transpose(0, 1) + self.module_bias[0])  # (B, M, h)
        for layer in range(1, cfg.layers):
            # a destination reads only the selected sources of the previous layer
            route = torch.softmax(between[:, layer - 1].masked_fill(~mask[:, None, layer - 1], -torch.inf), dim=-1)
            mixed = torch.bmm(route, out)
            out = F.silu(
                torch.matmul(mixed.transpose(0, 1), self.module_weight[layer]).transpose(0, 1) + self.module_bias[layer]
            )
        weights = torch.softmax(final.masked_fill(~mask[:, -1], -torch.inf), dim=-1).unsqueeze(1)
        return torch.bmm(weights, out).squeeze(1)

    def _head(self, features: Tensor) -> tuple[Tensor, Tensor]:
        mean, log_std = self.head(features).chunk(2, dim=-1)
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)
        return mean, log_std


def make_base(env: Any, config: ModularNetConfig) -> SoftModularActor | PixelModularActor:
    """The soft-modular base network for ``env`` (a :class:`modec.policies.EnvSpec`): MLP modules
    over the state, or conv modules over pixels (:mod:`modec.policies.pixels`)."""
    if env.pixels:
        from modec.policies.pixels import PixelModularActor

        if config.image_size != env.image_size:
            raise ValueError(f"net.image_size {config.image_size} differs from the observation's {env.image_size}")
        return PixelModularActor(env.n_tasks, env.action_dim, config)
    return SoftModularActor(env.obs_dim, env.action_dim, config, state_dim=env.state_dim)
