"""MoDeC's selection networks and device adapters (state configuration).

* :class:`ModuleSelector` (pi_ms, on the device): one forward gives, for every module budget k
  from L (one module per layer) to L x M, the mask of k modules to run. Its layout is Table
  A.3's in MLP form: a shared feature extractor (two fc layers standing in for the two convs),
  then 256-d fc x 2, then one head of L x M logits per k.
* :class:`IterativeSelector` (pi_ims, on the learner only): picks modules one at a time, given
  the observation, the modules picked so far, the budget k and the picks left; actor and twin
  critic over the L x M modules share the feature extractor, as Table A.3 says.
* :class:`DeviceAdapter` (per device, on the device's CPU): predicts the decision latency of a
  mask from how many modules of each layer it uses, fitted from that device's own latency
  samples; with it the actor turns the step's constraint into the largest budget that fits.

A feasible mask has at least one module per layer. :func:`project` turns logits into one: the
best module of each layer first, then the best of the rest until k are chosen.
"""

from __future__ import annotations

from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.emulation.devices import PROFILES
from modec.policies.networks import make_base
from modec.topology import ModularNetConfig


def budgets(config: ModularNetConfig) -> range:
    """Every module budget k a feasible mask can have: L .. L x M."""
    return range(config.layers, config.layers * config.modules + 1)


def project(logits: Tensor, k: Tensor, layers: int, modules: int) -> Tensor:
    """Feasible masks of ``k`` modules (``logits``: (..., L*M), ``k``: (...) ints) -> bool (..., L*M).

    The best module of every layer is always in; the remaining k - L come in order of logit.
    """
    grid = logits.reshape(*logits.shape[:-1], layers, modules)
    best = F.one_hot(grid.argmax(-1), modules).bool().reshape(logits.shape)
    rest = logits.masked_fill(best, -torch.inf)
    order = rest.argsort(dim=-1, descending=True)
    rank = torch.empty_like(order).scatter_(-1, order, torch.arange(logits.shape[-1]).expand_as(order))
    return best | (rank < (k - layers).unsqueeze(-1))


def layer_counts(mask: Tensor, layers: int, modules: int) -> Tensor:
    """Modules used per layer, as fractions of M: (..., L*M) -> (..., L) float."""
    return mask.reshape(*mask.shape[:-1], layers, modules).float().mean(-1)


class _Extractor(nn.Module):
    """Table A.3's feature extractor in MLP form: two fc layers over state + task one-hot."""

    def __init__(self, obs_dim: int, out: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim, 64), nn.SiLU(), nn.Linear(64, out), nn.SiLU())

    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs)


def extractor_for(env) -> nn.Module:
    """Table A.3's feature extractor for ``env``: fc layers on the state, its convs on pixels."""
    if env.pixels:
        from modec.policies.pixels import PixelExtractor

        return PixelExtractor(env.n_tasks, env.image_size)
    return _Extractor(env.obs_dim)


class ModuleSelector(nn.Module):
    """pi_ms: every budget's mask logits in one forward: (B, obs_dim) -> (B, K, L*M)."""

    def __init__(self, env, config: ModularNetConfig, hidden: int = 256) -> None:
        super().__init__()
        self.config = config
        self.k = torch.tensor(list(budgets(config)))
        self.extractor = extractor_for(env)
        n = config.layers * config.modules
        self.head = nn.Sequential(
            nn.Linear(128, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, len(self.k) * n)
        )

    def forward(self, obs: Tensor) -> Tensor:
        n = self.config.layers * self.config.modules
        return self.head(self.extractor(obs)).reshape(obs.shape[0], len(self.k), n)

    def masks(self, obs: Tensor) -> Tensor:
        """Feasible masks, (B, K, L*M) bool; row j has budget ``self.k[j]``."""
        logits = self(obs)
        return project(logits, self.k.expand(obs.shape[0], -1), self.config.layers, self.config.modules)


class IterativeSelector(nn.Module):
    """pi_ims: the next module to pick. Inputs: obs, the picked mask (B, L*M), budget k and picks left.

    A decision's input is ``[extractor(obs), picked, k / n, left / n]`` into each head's first fc
    layer. A minibatch unrolls every observation into one decision per pick (about ten rows per
    observation), so :meth:`heads` runs the extractor and the first layer's feature part once per
    observation and gathers them per decision: the same function, a third less work.
    """

    FEATURES = 128  # the extractor's width: the first FEATURES inputs of each head's first layer

    def __init__(self, env, config: ModularNetConfig, hidden: int = 256) -> None:
        super().__init__()
        self.config = config
        n = config.layers * config.modules
        self.extractor = extractor_for(env)

        def head() -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(self.FEATURES + n + 2, hidden),
                nn.SiLU(),
                nn.Linear(hidden, hidden),
                nn.SiLU(),
                nn.Linear(hidden, n),
            )

        self.actor, self.q1, self.q2 = head(), head(), head()

    def _decision(self, picked: Tensor, k: Tensor, left: Tensor) -> Tensor:
        n = self.config.layers * self.config.modules
        return torch.cat([picked.float(), (k.float() / n)[:, None], (left.float() / n)[:, None]], 1)

    def observe(self, features: Tensor, names: tuple[str, ...] = ("actor", "q1", "q2")) -> dict[str, Tensor]:
        """The part of each named head's first layer that reads ``features`` (``extractor(obs)``,
        one row per observation): computed once, whatever the number of decisions on it."""
        return {name: F.linear(features, self._first(name).weight[:, : self.FEATURES]) for name in names}

    def heads(
        self, observed: dict[str, Tensor], rows: Tensor, picked: Tensor, k: Tensor, left: Tensor
    ) -> dict[str, Tensor]:
        """Each head of ``observed`` (from :meth:`observe`) for decision ``i`` on observation
        ``rows[i]``: ``head(cat(extractor(obs)[rows], picked, k / n, left / n))``, computed in two parts."""
        decision = self._decision(picked, k, left)
        outputs = {}
        for name, own in observed.items():
            first = self._first(name)
            hidden = own[rows] + F.linear(decision, first.weight[:, self.FEATURES :], first.bias)
            outputs[name] = self._head(name)[1:](hidden)
        return outputs

    def _head(self, name: str) -> nn.Sequential:
        if name not in ("actor", "q1", "q2"):
            raise ValueError(f"pi_ims has the heads actor, q1 and q2, not {name!r}")
        return cast(nn.Sequential, getattr(self, name))

    def _first(self, name: str) -> nn.Linear:
        return cast(nn.Linear, self._head(name)[0])

    def allowed(self, picked: Tensor, left: Tensor) -> Tensor:
        """Modules that may come next: unpicked ones, and only in uncovered layers when the picks
        left are just enough to give every uncovered layer one."""
        cfg = self.config
        grid = picked.reshape(-1, cfg.layers, cfg.modules)
        uncovered = ~grid.any(-1)  # (B, L)
        must_cover = left == uncovered.sum(-1)
        in_uncovered = uncovered[:, :, None].expand(-1, -1, cfg.modules).reshape(picked.shape)
        return ~picked & (~must_cover[:, None] | in_uncovered)

    @torch.no_grad()
    def greedy(self, obs: Tensor, k: Tensor) -> Tensor:
        """Its deterministic masks: picks the most probable allowed module until k are picked
        (each step computes only the rows whose budget is not yet spent)."""
        n = self.config.layers * self.config.modules
        picked = torch.zeros(obs.shape[0], n, dtype=torch.bool)
        observed = self.observe(self.extractor(obs), ("actor",))
        for step in range(int(k.max())):
            rows = (step < k).nonzero().squeeze(1)
            left, before = k[rows] - step, picked[rows]
            logits = self.heads(observed, rows, before, k[rows], left)["actor"]
            logits = logits.masked_fill(~self.allowed(before, left), -torch.inf)
            picked[rows] |= F.one_hot(logits.argmax(-1), n).bool()
        return picked


class DeviceAdapter(nn.Module):
    """Predicted decision latency (ms) of a mask on one device, from its modules per layer."""

    fitted: Tensor  # buffers (register_buffer), declared for the type checker
    scale_ms: Tensor
    margin: Tensor

    def __init__(self, layers: int, hidden: int = 32) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(layers, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1)
        )
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        self.register_buffer("scale_ms", torch.ones(()))  # targets are fitted in units of this
        self.register_buffer("margin", torch.zeros(()))  # bound = prediction * (1 + margin)

    def forward(self, counts: Tensor) -> Tensor:
        return self.net(counts).squeeze(-1) * self.scale_ms

    def bound_ms(self, counts: Tensor) -> Tensor:
        """The latency the adapter expects a mask to stay within (its quantile of the samples)."""
        return self(counts) * (1 + self.margin)


class ModecNetwork(nn.Module):
    """What the learner publishes and an actor runs: base network, pi_ms and one adapter per device."""

    def __init__(self, env, config: ModularNetConfig, selector_hidden: int, adapter_hidden: int) -> None:
        super().__init__()
        self.config = config
        self.base = make_base(env, config)
        self.selector = ModuleSelector(env, config, selector_hidden)
        self.adapters = nn.ModuleDict({name: DeviceAdapter(config.layers, adapter_hidden) for name in PROFILES})

    def forward(self, obs: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return self.base(obs, mask)

    def adapter(self, device: str) -> DeviceAdapter:
        """``device``'s adapter (typed: an nn.ModuleDict holds Modules)."""
        return cast(DeviceAdapter, self.adapters[device])


__all__ = ["DeviceAdapter", "IterativeSelector", "ModecNetwork", "ModuleSelector", "budgets", "layer_counts", "project"]
