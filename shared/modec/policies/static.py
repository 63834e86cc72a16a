"""``static``: the full soft-modular network every step, whatever the constraint (no adaptation)."""

from __future__ import annotations

import time
from types import MappingProxyType

import numpy as np
import torch

from modec.devices import DeviceProfile, ExecutionTrace
from modec.policies.base import PolicyOutput
from modec.policies.networks import ModularNetConfig, SoftModularActor
from modec.sac.learning import sample_action


def full_network_units(config: ModularNetConfig) -> dict[str, dict[str, int]]:
    """Topology units the full base network executes for one decision."""
    base = {"overhead": 1, "state_encoder": 1, "task_encoder": 1, "routing": 1, "actor_head": 1}
    base.update({f"module.l{layer + 1}": config.modules for layer in range(config.layers)})
    return {"base": base}


class StaticPolicy:
    """Runs every module every step; misses the deadline whenever the device is too slow."""

    name = "static"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        device: DeviceProfile,
        config: ModularNetConfig | None = None,
    ) -> None:
        self.network = SoftModularActor(obs_dim, action_dim, config)
        self.device = device
        self._units = MappingProxyType(full_network_units(self.network.config))

    @torch.inference_mode()
    def act(self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False) -> PolicyOutput:
        start = time.perf_counter()
        mean, log_std = self.network(torch.from_numpy(obs).unsqueeze(0))
        action = torch.tanh(mean) if deterministic else sample_action(mean, log_std)[0]
        wall_ms = (time.perf_counter() - start) * 1e3
        trace = ExecutionTrace(units=self._units, wall_ms={"base": wall_ms}, executed_fraction=1.0)
        return PolicyOutput(action=action.squeeze(0).numpy(), trace=trace)
