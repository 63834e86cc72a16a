"""DS-Net on the device: the step's constraint picks a width ratio, the actor runs at that width.

The width is chosen by the acting network's :class:`modec.policies.choices.ChoiceLatency` table:
uniformly over the five ratios while the device samples (its first ``latency_samples`` steps, so
every width's latency is measured), then the largest ratio whose bound on this device fits the
constraint (the smallest when none does, the full width when there is no deadline). The bounds
are learned from this device's own samples, never read from its profile. The table lookup is
host work of a few microseconds and is not charged as a unit of its own; its wall time is in
the "base" component with the actor's. ``executed_fraction`` is the share of the full width's
MACs that ran (the twin's MACs at that width over the full width's).
"""

from __future__ import annotations

import time
from types import MappingProxyType

import numpy as np
import torch

from modec.emulation.devices import ExecutionTrace
from modec.policies.base import EnvSpec, PolicyOutput
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.dsnet.networks import FULL, RATIOS, make_actor
from modec.policies.dsnet.twins import decision_units, dsnet_units, width_unit
from modec.policies.inference import actions_by_option


class DSNetPolicy:
    """The acting side of ``dsnet`` on one device (``device`` names its row of the latency table)."""

    name = "dsnet"

    def __init__(self, env: EnvSpec, image_size: int, dsnet: DSNetConfig, device: str, seed: int = 0) -> None:
        self.network = make_actor(env, dsnet, image_size)
        self.network.latency.is_fitted(device)  # an unknown device fails here, not at the first step
        self.device = device
        self.units = dsnet_units(dsnet, image_size, env.n_tasks, env.action_dim)
        self.rng = np.random.default_rng([seed, 0xD5])  # widths drawn while the device samples
        full = self.units[width_unit(FULL)].macs
        self._units = [MappingProxyType(decision_units(o)["base"]) for o in range(len(RATIOS))]
        self._fraction = [self.units[width_unit(o)].macs / full for o in range(len(RATIOS))]

    def smallest_units(self) -> dict[str, dict[str, int]]:
        """The 0.125 network."""
        return {"base": dict(self._units[0])}

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        return self.act_batch(obs[None], np.array([constraint_ms]), deterministic, mean_action)[0]

    @torch.inference_mode()
    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """Each row's width chosen as alone (in row order), then one forward per width that any row
        runs (see :func:`modec.policies.base.act_batch`)."""
        start = time.perf_counter()
        options = [self.network.latency.choose(self.device, float(c), self.rng) for c in constraints_ms]
        x = torch.from_numpy(np.ascontiguousarray(obs))
        actions = actions_by_option(self.network, x, options, deterministic or mean_action)
        wall_ms = (time.perf_counter() - start) * 1e3 / len(obs)
        out = []
        for action, option in zip(actions, options, strict=True):
            trace = ExecutionTrace(
                {"base": self._units[option]}, {"base": wall_ms}, self.units, executed_fraction=self._fraction[option]
            )
            out.append(PolicyOutput(action=action, trace=trace, executed={"width_option": np.int8(option)}))
        return out


__all__ = ["DSNetPolicy"]
