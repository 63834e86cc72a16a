"""``dsnet``: DS-Net (seed B.2, Tables A.8, A.9), a slimmable actor whose width follows the constraint.

On the device: the step's constraint picks one of five width ratios {0.125, 0.25, 0.5, 0.75, 1.0}
(the largest whose latency bound, learned from this device's own samples, fits), and the actor
runs only that width (:mod:`modec.policies.dsnet.acting`). On the learner: SAC trains the actor
at each row's executed width plus a sandwich-rule share of other widths, and each device's
latency table is fitted from its samples (:mod:`modec.policies.dsnet.learning`). The actor is
Table A.8's topology (fc layers on the state, convs on pixels), charged as its pixel twin at the
width that ran (:mod:`modec.policies.dsnet.twins`). Its own settings are ``--dsnet.*``
(:class:`DSNetConfig`); the seed's SAC values for it are ``--sac-preset paper``.

Choices where the seed is silent, each documented where it is made: Swish, not Table A.9's ReLU
(``dsnet.activation``); switchable layer normalisation for the "batchnorm"
(:mod:`~modec.policies.dsnet.networks`); the task one-hot joins at the 512-d fc on pixels
(:mod:`~modec.policies.dsnet.pixels`); the width by the latency table (:mod:`~modec.policies.choices`);
the sandwich-rule row mix (``dsnet.width_mix``); executed fraction = share of the full width's MACs.
"""

from __future__ import annotations

from typing import Any

from modec.policies.base import EnvSpec, PolicyBuilder
from modec.policies.dsnet.acting import DSNetPolicy
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.dsnet.learning import COLUMN, FIGURES, DSNetLearner
from modec.policies.registry import register
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


class DSNetBuilder(PolicyBuilder[DSNetConfig]):
    """The ``dsnet`` policy. Of the run's ``net`` settings it reads only ``image_size`` (the pixel
    input and the twin's size): its topology is its own (``--dsnet.*``)."""

    name = "dsnet"
    config_class = DSNetConfig
    figures = FIGURES

    def identity(self) -> dict[str, Any]:
        """What of its settings shapes the actor (a checkpoint must agree on it)."""
        return self.config.model_dump(mode="json", include={"encoder_width", "block_widths", "fc_widths", "activation"})

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        column = Column(COLUMN, "int8", doc="width ratio that ran: index into 0.125, 0.25, 0.5, 0.75, 1.0")
        return TransitionSpec.of(env.obs_dim, env.action_dim, executed=[column], obs_dtype=env.obs_dtype)

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> DSNetPolicy:
        return DSNetPolicy(env, net.image_size, self.config, device, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> DSNetLearner:
        return DSNetLearner(env, net.image_size, sac, self.config, seed, self.learning)


BUILDER = register(DSNetBuilder())
__all__ = ["BUILDER", "DSNetBuilder", "DSNetConfig", "DSNetLearner", "DSNetPolicy"]
