"""The policy interface every dynamic-inference policy implements (DESIGN decision 6)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from torch import nn

from modec.devices import DeviceProfile, ExecutionTrace


@dataclass(frozen=True)
class PolicyOutput:
    """An action and what was executed to compute it."""

    action: np.ndarray  # float32 (action_dim,), in [-1, 1]
    trace: ExecutionTrace


class Policy(Protocol):
    """Given observation (state + task one-hot) and the step's constraint, act.

    ``network`` is the module whose parameters the learner trains and publishes; ``act`` runs only
    as much of it as the constraint allows on ``device`` and reports what ran.
    """

    name: str
    network: nn.Module
    device: DeviceProfile

    def act(self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False) -> PolicyOutput: ...
