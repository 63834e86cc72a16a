"""``rlaa``: RL-AA (seed 000, appendix B.5, Tables A.10, A.11) as a policy builder.

A high-level policy picks, every step, one of four low-level policies: low-level policy i is one
nested network cut after its trunk layer i, with a head of its own. On the device the high-level
policy reads the observation and this device's per-depth latency bounds over the step's
constraint, picks among the depths whose bound fits, and only that depth's layers and head run
and are charged (:mod:`modec.policies.rlaa.acting`). On the learner: the low-level policies by SAC
with the depth as the actor's condition, the high-level policy by discrete SAC on R_high, and each
device's latency table from its own samples (:mod:`modec.policies.rlaa.learning`). Transitions
carry the depth that ran (``depth_option``, 0-based).
"""

from __future__ import annotations

from typing import Any

from modec.policies.base import EnvSpec, PolicyBuilder
from modec.policies.registry import register
from modec.policies.rlaa.acting import RLAAPolicy, rlaa_units
from modec.policies.rlaa.config import RLAAConfig
from modec.policies.rlaa.learning import FIGURES, RLAALearner
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


class RLAABuilder(PolicyBuilder[RLAAConfig]):
    name = "rlaa"
    config_class = RLAAConfig
    figures = FIGURES

    def identity(self) -> dict[str, Any]:
        """The settings that shape RL-AA's networks (a checkpoint must agree on them)."""
        shapes = {"trunk_widths", "head_hidden", "critic_hidden", "high_extractor", "high_hidden"}
        return self.config.model_dump(mode="json", include=shapes)

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        depth = Column("depth_option", "int8", doc="the low-level policy that ran: its depth - 1 (0: layer 1 only)")
        sampled = Column("depth_sampled", "bool", doc="drawn uniformly: the device's latency table was not fitted yet")
        return TransitionSpec.of(env.obs_dim, env.action_dim, executed=[depth, sampled], obs_dtype=env.obs_dtype)

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> RLAAPolicy:
        return RLAAPolicy(env, net, self.config, device, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> RLAALearner:
        return RLAALearner(env, net, sac, self.config, seed, self.learning)


BUILDER = register(RLAABuilder())
__all__ = ["BUILDER", "RLAABuilder", "RLAAConfig", "RLAALearner", "RLAAPolicy", "rlaa_units"]
