"""D2NN's networks: the regular nodes (MoDeC's soft-modular base network) and the control nodes.

* Regular nodes: :func:`modec.policies.networks.make_base` as it is (MLP modules on the state,
  conv modules on pixels); a mask says which modules run, and the rest are not computed.
* Control nodes (:class:`ControlNodes`): one per modular layer, each choosing the non-empty
  subset of its layer's M modules that runs (2^M - 1 choices), in layer order. They have the
  module selection network's architecture (Table A.3): a feature extractor (its convs on pixels,
  two fc layers standing in on the state: :func:`modec.policies.modec.networks.extractor_for`)
  shared by the nodes, then per node 256-d fc x 2 and one Q-value per subset. Node l reads the
  extracted features, the modules chosen by the nodes before it, its slack (the share of the
  optional modules' latency the step's constraint leaves it, from this device's latency table)
  and whether the table is known yet.

The nodes act by soft Q-learning's policy relative to a reference policy: the sampling phase's,
a module count uniformly then a subset of that count uniformly (restricted to what is allowed),
reweighted by exp(Q / alpha). Before the Q-values have learned anything the nodes thus draw
every module count the constraint allows equally often, not the mid-sized subsets a uniform
choice over subsets would favour (of 4 modules there are 6 pairs and one set of all 4).

In the original D2NN a control node reads the output of the regular node before it. Here, as
the seed says, they are the module selection network: they read the observation, so nothing
they compute waits for the base network. All L run in one invocation before it, each node's
choice feeding the next on the accelerator, and only the final mask is read back (one
readback, not one per node: four nodes each synchronising with the host would cost 4 x 2.45
= 9.8 ms of Orin's 12 ms, less than the 3.68 ms of one module per layer left for the base).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from modec.errors import ConfigError
from modec.policies.d2nn.latency import LayerLatency
from modec.policies.modec.networks import extractor_for
from modec.policies.networks import make_base
from modec.topology import ModularNetConfig

MAX_MODULES = 8  # 255 subsets a node: the Q head stays small
FEATURES = 128  # what extractor_for gives


def check_net(config: ModularNetConfig) -> None:
    """ConfigError unless every layer's subsets can be scored by one Q head."""
    if config.modules > MAX_MODULES:
        raise ConfigError(
            f"net.modules = {config.modules}: d2nn's control nodes score every non-empty subset of a "
            f"layer's modules (2^M - 1 of them); use --net.modules <= {MAX_MODULES}"
        )


def subset_table(modules: int) -> Tensor:
    """Every non-empty subset of M modules as a bool (2^M - 1, M) table: row s is the bits of s + 1."""
    codes = torch.arange(1, 2**modules)
    return (codes[:, None] >> torch.arange(modules)) & 1 == 1


def subset_index(mask: Tensor) -> Tensor:
    """The row of :func:`subset_table` that a non-empty (..., M) bool mask is."""
    weights = 2 ** torch.arange(mask.shape[-1])
    return (mask.long() * weights).sum(-1) - 1


class ControlNodes(nn.Module):
    """The L control nodes: ``q(layer, x)`` gives node ``layer``'s Q-value of every subset."""

    subsets: Tensor  # buffers (register_buffer), declared for the type checker
    sizes: Tensor
    log_prior: Tensor

    def __init__(self, env, config: ModularNetConfig, hidden: int = 256) -> None:
        super().__init__()
        check_net(config)
        self.config = config
        self.register_buffer("subsets", subset_table(config.modules), persistent=False)
        self.register_buffer("sizes", self.subsets.sum(-1), persistent=False)
        # the reference policy: a module count uniformly, then a subset of that count uniformly
        per_count = torch.bincount(self.sizes)[self.sizes].float()
        self.register_buffer("log_prior", -(per_count * config.modules).log(), persistent=False)
        self.extractor = extractor_for(env)
        n_in = FEATURES + config.layers * config.modules + 2

        def node() -> nn.Sequential:
            return nn.Sequential(
                nn.Linear(n_in, hidden),
                nn.SiLU(),
                nn.Linear(hidden, hidden),
                nn.SiLU(),
                nn.Linear(hidden, len(self.sizes)),
            )

        self.nodes = nn.ModuleList([node() for _ in range(config.layers)])

    def features(self, obs: Tensor) -> Tensor:
        """The extractor's features of ``obs``, shared by every node: (B, obs_dim) -> (B, 128)."""
        return self.extractor(obs)

    def inputs(self, features: Tensor, before: Tensor, slack: Tensor, known: Tensor) -> Tensor:
        """A node's input: features (B, 128), modules chosen before it (B, L*M), slack and known (B,)."""
        return torch.cat([features, before.float(), slack[:, None].float(), known[:, None].float()], 1)

    def q(self, layer: int, x: Tensor) -> Tensor:
        return self.nodes[layer](x)

    def allowed(self, fit: Tensor) -> Tensor:
        """Subsets no larger than the modules that fit, (B,) ints -> (B, S) bool."""
        return self.sizes <= fit[:, None]

    def log_policy(self, q: Tensor, allowed: Tensor, alpha: float) -> Tensor:
        """Soft Q-learning's policy over the allowed subsets: the reference policy (restricted to
        them) reweighted by exp(Q / alpha); log-probabilities, -inf where not allowed."""
        return torch.log_softmax((q / alpha + self.log_prior).masked_fill(~allowed, -torch.inf), -1)

    def soft_value(self, q: Tensor, allowed: Tensor, alpha: float) -> Tensor:
        """alpha * log E_ref[exp(Q / alpha)] over the allowed subsets (the reference restricted to them)."""
        prior = self.log_prior.expand_as(q).masked_fill(~allowed, -torch.inf)
        return alpha * (torch.logsumexp(q / alpha + prior, -1) - torch.logsumexp(prior, -1))


class D2NNNetwork(nn.Module):
    """What the learner publishes and an actor runs: regular nodes, control nodes, latency table."""

    def __init__(self, env, config: ModularNetConfig, hidden: int) -> None:
        super().__init__()
        self.config = config
        self.base = make_base(env, config)
        self.control = ControlNodes(env, config, hidden)
        self.latency = LayerLatency(config.layers, config.modules)

    def forward(self, obs: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        return self.base(obs, mask)


__all__ = ["FEATURES", "MAX_MODULES", "ControlNodes", "D2NNNetwork", "check_net", "subset_index", "subset_table"]
