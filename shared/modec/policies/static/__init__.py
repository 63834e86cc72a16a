"""``static``: the full soft-modular network every step, whatever the constraint (no adaptation).

Its transitions carry the module mask that ran (always every module) beside the core columns;
it learns by plain SAC on obs, action, reward, next_obs and terminated.
"""

from __future__ import annotations

import time
from types import MappingProxyType

import numpy as np

from modec.emulation.devices import ExecutionTrace
from modec.emulation.twins import full_network_units, modular_base_units
from modec.policies.base import EnvSpec, PolicyBuilder, PolicyOutput
from modec.policies.inference import SoftModularForward, draw_action, draw_actions
from modec.policies.networks import SoftModularActor, make_base
from modec.policies.registry import register
from modec.policies.sac import SAC_FIGURES, SACLearner
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


def mask_column(config: ModularNetConfig) -> Column:
    return Column("module_mask", "bool", (config.layers, config.modules), "modules that ran, per layer")


class StaticPolicy:
    """Runs every module every step; misses the deadline whenever the device is too slow."""

    name = "static"

    def __init__(self, env: EnvSpec, config: ModularNetConfig | None = None, seed: int = 0) -> None:
        self.network = make_base(env, config or ModularNetConfig())
        # on the state, the batch-1 forward runs in numpy on the network's own weights
        self.forward = SoftModularForward(self.network) if isinstance(self.network, SoftModularActor) else None
        self.rng = np.random.default_rng([seed, 0x57A])  # exploration noise
        config = self.network.config
        self.units = modular_base_units(config, env.n_tasks, env.action_dim)  # what the device charges
        self._units = MappingProxyType(full_network_units(config))
        self._executed = MappingProxyType({"module_mask": np.ones((config.layers, config.modules), dtype=bool)})

    def smallest_units(self) -> dict[str, dict[str, int]]:
        return dict(self._units)  # static cannot shrink

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        start = time.perf_counter()
        action = draw_action(self.network, self.forward, obs, self.rng, deterministic or mean_action)
        wall_ms = (time.perf_counter() - start) * 1e3
        trace = ExecutionTrace(self._units, {"base": wall_ms}, self.units, executed_fraction=1.0)
        return PolicyOutput(action=action, trace=trace, executed=self._executed)

    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """:meth:`act` for every row of ``obs`` in one forward (see :func:`modec.policies.base.act_batch`)."""
        start = time.perf_counter()
        actions = draw_actions(self.network, obs, self.rng, deterministic or mean_action)
        wall_ms = (time.perf_counter() - start) * 1e3 / len(obs)
        trace = ExecutionTrace(self._units, {"base": wall_ms}, self.units, executed_fraction=1.0)
        return [PolicyOutput(action=action, trace=trace, executed=self._executed) for action in actions]


class StaticBuilder(PolicyBuilder[None]):
    """The ``static`` policy: full network, SAC on the core columns (it has no settings of its own)."""

    name = "static"
    figures = {"sac": SAC_FIGURES}  # what its learner reports, per schedule: figure -> (plot, unit)

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        return TransitionSpec.of(env.obs_dim, env.action_dim, executed=[mask_column(net)], obs_dtype=env.obs_dtype)

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> StaticPolicy:
        return StaticPolicy(env, net, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> SACLearner:
        return SACLearner(make_base(env, net), env, sac, seed, self.learning)


BUILDER = register(StaticBuilder())
