"""``d2nn``: Dynamic Deep Neural Networks (Liu & Deng 2018) as the seed's baseline (Table A.7).

Regular nodes are MoDeC's soft-modular base network modules; control nodes with the module
selection network's architecture (Table A.3) decide which modules run, one node per modular
layer choosing that layer's subset, in layer order. What each node may choose follows the step's
constraint on this device through a latency table fitted from the device's own samples; which
of those it chooses is learned by Q-learning on the task reward shaped by a usage penalty whose
coefficient is a Lagrange multiplier steered to a target miss rate. The regular nodes train by
SAC under each row's executed mask. Details and every choice the seed leaves open:
:mod:`~modec.policies.d2nn.networks` (the nodes), :mod:`~modec.policies.d2nn.acting` (the
decision and its charge), :mod:`~modec.policies.d2nn.learning` (the reward, lambda, schedules),
:mod:`~modec.policies.d2nn.latency` (the device table).

Executed columns: ``module_mask`` (L, M) bool, and what the control nodes saw: ``control_slack``
and ``control_fit`` per node, ``control_sampled`` (the device's table was still sampling).
"""

from __future__ import annotations

from typing import Any

from modec.policies.base import EnvSpec, PolicyBuilder
from modec.policies.d2nn.acting import D2NNPolicy, d2nn_units
from modec.policies.d2nn.config import D2NNConfig
from modec.policies.d2nn.learning import FIGURES, D2NNLearner
from modec.policies.d2nn.networks import check_net
from modec.policies.registry import register
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


class D2NNBuilder(PolicyBuilder[D2NNConfig]):
    name = "d2nn"
    config_class = D2NNConfig
    figures = FIGURES

    def identity(self) -> dict[str, Any]:
        """What of the settings shapes the networks (a checkpoint must agree on it)."""
        return self.config.model_dump(mode="json", include={"control_hidden"})

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        check_net(net)
        layers = (net.layers,)
        return TransitionSpec.of(
            env.obs_dim,
            env.action_dim,
            executed=[
                Column("module_mask", "bool", (net.layers, net.modules), "modules that ran, per layer"),
                Column("control_slack", "float32", layers, "each node's slack: share of optional-module ms left"),
                Column("control_fit", "int8", layers, "modules of each node's layer that fit the constraint"),
                Column("control_sampled", "bool", doc="drawn uniformly: the device's latency table was sampling"),
            ],
            obs_dtype=env.obs_dtype,
        )

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> D2NNPolicy:
        return D2NNPolicy(env, net, self.config, device, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> D2NNLearner:
        return D2NNLearner(env, net, sac, self.config, seed, self.learning)


BUILDER = register(D2NNBuilder())
__all__ = ["BUILDER", "D2NNBuilder", "D2NNConfig", "D2NNLearner", "D2NNPolicy", "d2nn_units"]
