"""DRNet on the device: per cell, the RouterNet's gates, the latency guard, then only the open branches.

Per step and cell: the router sees the cell's input node, the task and two budget features (what
the step's constraint leaves for conv branches, by this device's own latency table) and asks for
the conv branches whose weight beats the skip's (p > 0.5); the guard closes the least confident
of them that do not fit what is left; the cell computes only the open ones. Until the device's
table is fitted (its first ``latency_samples`` steps: the sampling phase) each cell instead runs a
uniformly random number (0 to n) of uniformly chosen conv branches, so the samples cover every
usage. Without a deadline every conv branch runs. The policy never reads the device profile.
"""

from __future__ import annotations

import numpy as np
import torch

from modec.emulation.costs import UnitCatalog
from modec.emulation.devices import ExecutionTrace, device_index
from modec.policies.base import EnvSpec, ExecutedColumns, PolicyOutput
from modec.policies.drnet.config import DRNetConfig
from modec.policies.drnet.networks import DRNetNetwork
from modec.policies.drnet.twins import decision_units, drnet_units
from modec.sac.learning import sample_action


def units_for(env: EnvSpec, config: DRNetConfig, image_size: int) -> UnitCatalog:
    """What a DRNet trace counts, each unit with its pixel twin's shape at ``image_size``."""
    return drnet_units(config, image_size, env.n_tasks, env.action_dim)


class DRNetPolicy:
    """The acting side of ``drnet`` on one device (``device`` names its latency table, nothing else)."""

    name = "drnet"

    def __init__(self, env: EnvSpec, config: DRNetConfig, image_size: int, device: str, seed: int = 0) -> None:
        self.device_index = device_index(device)  # an unknown device fails before anything is built
        self.network = DRNetNetwork(env, config, image_size)
        self.config, self.device = config, device
        self.units = units_for(env, config, image_size)
        self.rng = np.random.default_rng([seed, 0xD7E])  # gates drawn while the device samples
        self.cells, self.n = len(config.cell_widths), self.network.n

    def smallest_units(self) -> dict[str, dict[str, int]]:
        """Routers, guard, stem, input nodes and heads, every conv branch off (skips only)."""
        return decision_units(self.config, [0] * self.cells)

    def _draw(self, cell: int, rows: int = 1) -> torch.Tensor:
        """Gates of a uniformly random usage, (rows, n): in each row k of the n conv branches, k
        uniform in 0..n."""
        gates = torch.zeros(rows, self.n, dtype=torch.bool)
        for row in range(rows):
            k = int(self.rng.integers(0, self.n + 1))
            gates[row, self.rng.choice(self.n, size=k, replace=False)] = True
        return gates

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        return self.act_batch(obs[None], np.array([constraint_ms]), deterministic, mean_action)[0]

    @torch.inference_mode()
    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """Every row's decision in one (:meth:`DRNetNetwork.decide_rows`; see
        :func:`modec.policies.base.act_batch`; while the device samples, the random gates are
        drawn cell by cell across the rows)."""
        sampling = not bool(self.network.latency.fitted[self.device_index])
        x = torch.from_numpy(np.ascontiguousarray(obs))
        constraints = torch.as_tensor(np.asarray(constraints_ms, dtype=np.float32))
        decision = self.network.decide_rows(x, constraints, self.device_index, self._draw if sampling else None)
        mean, log_std = decision.mean, decision.log_std
        actions = (torch.tanh(mean) if deterministic or mean_action else sample_action(mean, log_std)[0]).numpy()
        ran = decision.gates.sum(2).tolist()
        closed = (decision.request & ~decision.gates).sum((1, 2)).tolist()
        gates = decision.gates.numpy()
        out = []
        for row in range(len(obs)):
            trace = ExecutionTrace(
                units=decision_units(self.config, ran[row]),
                wall_ms=decision.wall_ms,
                catalog=self.units,
                executed_fraction=sum(ran[row]) / (self.cells * self.n),  # the share of conv branches that ran
            )
            executed: ExecutedColumns = {
                "branch_mask": gates[row].copy(),
                "branches_closed": np.int16(closed[row] if not sampling else 0),
            }
            out.append(PolicyOutput(action=actions[row].copy(), trace=trace, executed=executed))
        return out


__all__ = ["DRNetPolicy", "units_for"]
