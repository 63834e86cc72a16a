"""An acting policy that sees its observations through the running normalisation its weights came
with (``--obs-norm``, :mod:`modec.learning.normalizer`)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from modec.learning.normalizer import ObsNormalizer
from modec.policies.base import ActingPolicy, PolicyOutput, act_batch


class NormalizedPolicy:
    """An acting policy that sees its observations through the network's ``obs_norm``."""

    def __init__(self, policy: ActingPolicy, normalizer: ObsNormalizer) -> None:
        self.policy = policy
        self.name, self.network, self.units = policy.name, policy.network, policy.units
        self.network.add_module("obs_norm", normalizer)  # published with the weights
        self.normalizer = normalizer

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        return self.policy.act(self.normalizer.normalise_one(obs), constraint_ms, deterministic, mean_action)

    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        return act_batch(self.policy, self.normalizer.normalise_one(obs), constraints_ms, deterministic, mean_action)

    def smallest_units(self) -> Mapping[str, Mapping[str, int]]:
        return self.policy.smallest_units()


__all__ = ["NormalizedPolicy"]
