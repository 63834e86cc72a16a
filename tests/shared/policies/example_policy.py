"""``example``: a policy that lives in the test tree, to show that a policy is one folder (here one
module) plus one line that names it.

It is registered when this module is imported: through ``MODEC_POLICY_MODULES=example_policy`` (the
test puts this folder on ``PYTHONPATH``), every process of ``modec up`` imports it, so
``--policy example``, ``--example.*`` and ``--example-preset`` exist there like any built-in
policy's settings. It runs a one-hidden-layer MLP, reports the width it ran as its executed column,
and learns by SAC through the shared schedule helper and learner skeleton.
"""

from __future__ import annotations

import time
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
from pydantic import Field
from torch import Tensor, nn

from modec.emulation.costs import Unit, catalog, linear
from modec.emulation.devices import ExecutionTrace
from modec.learning.schedule import sac_schedule
from modec.learning.scheduled import ScheduledLearner
from modec.policies import register
from modec.policies.base import EnvSpec, PolicyBuilder, PolicyOutput
from modec.policies.config import PolicyConfig
from modec.policies.inference import draw_action
from modec.policies.sac import SAC_FIGURES, make_critic
from modec.sac.config import SACConfig
from modec.sac.learning import SAC
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


class ExampleConfig(PolicyConfig):
    """The example policy's own settings (``--example.*``)."""

    POLICY: ClassVar[str] = "example"
    hidden: int = Field(default=32, ge=4, description="width of the policy's one hidden layer")


ExampleConfig.PRESETS = {"small": ExampleConfig(), "wide": ExampleConfig(hidden=64)}


class ExampleActor(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, hidden: int) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU())
        self.mean, self.log_std = nn.Linear(hidden, action_dim), nn.Linear(hidden, action_dim)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        h = self.body(obs)
        return self.mean(h), self.log_std(h).clamp(-5.0, 2.0)


class ExamplePolicy:
    name = "example"

    def __init__(self, env: EnvSpec, config: ExampleConfig, seed: int) -> None:
        self.network = ExampleActor(env.obs_dim, env.action_dim, config.hidden)
        self.units = catalog([Unit("mlp", (linear(env.obs_dim, config.hidden), linear(config.hidden, 8)), calls=1)])
        self._units = MappingProxyType({"base": {"mlp": 1}})
        self._executed = MappingProxyType({"hidden_used": np.int16(config.hidden)})
        self.rng = np.random.default_rng([seed, 0xE8])

    def smallest_units(self) -> dict[str, dict[str, int]]:
        return dict(self._units)

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        start = time.perf_counter()
        action = draw_action(self.network, None, obs, self.rng, deterministic or mean_action)
        trace = ExecutionTrace(self._units, {"base": (time.perf_counter() - start) * 1e3}, self.units)
        return PolicyOutput(action=action, trace=trace, executed=self._executed)


class ExampleLearner(ScheduledLearner[ExampleActor]):
    def __init__(self, env: EnvSpec, config: ExampleConfig, sac: SACConfig, seed: int) -> None:
        network = ExampleActor(env.obs_dim, env.action_dim, config.hidden)
        self.sac = SAC(network, env.obs_dim, env.action_dim, sac, seed=seed, critic=make_critic(env, sac))
        super().__init__(
            network, [(sac_schedule("sac", sac, networks=("mlp", "critic", "log_alpha")), self.sac.update)]
        )

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "sac": self.sac.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])


class ExampleBuilder(PolicyBuilder[ExampleConfig]):
    name = "example"
    config_class = ExampleConfig
    figures = {"sac": SAC_FIGURES}

    def identity(self) -> dict[str, Any]:
        return {"hidden": self.config.hidden}

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        column = Column("hidden_used", "int16", doc="width of the hidden layer that ran")
        return TransitionSpec.of(env.obs_dim, env.action_dim, executed=[column], obs_dtype=env.obs_dtype)

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> ExamplePolicy:
        return ExamplePolicy(env, self.config, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> ExampleLearner:
        return ExampleLearner(env, self.config, sac, seed)


BUILDER = register(ExampleBuilder())
