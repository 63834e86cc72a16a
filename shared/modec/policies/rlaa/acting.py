"""RL-AA on the device: the high-level policy picks a depth, the low-level network runs that deep.

Per step the high-level policy runs first (its own invocation, whose pick must come back to the
host before the low-level network can launch: component ``selection``), reading the observation
and each depth's latency bound on this device over the step's constraint. The pick is masked to
the depths whose bound fits the constraint (``fit_mask``; the shallowest when none fits), then
drawn from the policy (its argmax when deterministic). Until this device's latency table is fitted
(its first ``latency_samples`` steps, the sampling phase) the depth is drawn uniformly instead,
so every depth's latency is sampled (the high-level policy still runs and is charged, so the
samples hold its cost too); with no deadline (an infinite constraint) the full network runs.
Then trunk layers 1..i and head i run (component ``base``), and only those are charged.

The mask is our choice (the seed is silent). Unmasked, the policy would learn to avoid misses only
through R_high's miss penalty, after missing on each device at each constraint; masked, the bound
(a quantile of the device's own samples) keeps misses rare from the first fitted step, and the
policy learns what it is there for: which of the depths that fit is worth its latency.

Every unit is charged as its twin in the seed's pixel network at ``net.image_size`` whichever
observation runs on the host (:func:`rlaa_units`); convolutions padded "same" as the cost model's.
"""

from __future__ import annotations

import math
import time
from types import MappingProxyType

import numpy as np
import torch

from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, conv, linear, pool
from modec.emulation.devices import ExecutionTrace, device_index
from modec.errors import ConfigError
from modec.policies.base import EnvSpec, ExecutedColumns, PolicyOutput
from modec.policies.inference import actions_by_option
from modec.policies.rlaa.config import RLAAConfig
from modec.policies.rlaa.networks import RLAANetwork, allowed_depths, depth_features
from modec.topology import ModularNetConfig

HIGH_LEVEL = "high_level"
OVERHEAD = "overhead"


def trunk_unit(layer: int) -> str:
    """Name of trunk layer ``layer`` (0-based) in a trace."""
    return f"trunk.l{layer + 1}"


def head_unit(depth: int) -> str:
    """Name of the head of depth ``depth`` (0-based) in a trace."""
    return f"head.d{depth + 1}"


def rlaa_units(env: EnvSpec, image_size: int, config: RLAAConfig) -> UnitCatalog:
    """The pixel twins at ``image_size``: high-level policy, the low level's call, trunk layers, heads."""
    n_tasks, depths = env.n_tasks, config.depths
    first, second = config.high_extractor
    ops: list[Op] = []
    op, s = pool(image_size, 3, 4)
    ops.append(op)
    op, s = conv(s, 3, first, 6, 2)
    ops.append(op)
    op, s = pool(s, first, 2)
    ops.append(op)
    op, s = conv(s, first, second, 6, 2)
    ops.append(op)
    op, s = pool(s, second, s)  # the average pool to 1 x 1
    ops.append(op)
    n_in = second + n_tasks + depths  # the task one-hot and the depth features join the fc
    for width in config.high_hidden:
        ops.append(linear(n_in, width))
        n_in = width
    ops.append(linear(n_in, depths))
    units = [Unit(HIGH_LEVEL, tuple(ops), calls=1, readbacks=1), Unit(OVERHEAD, calls=1)]
    c_in, s = 3, image_size
    for layer, width in enumerate(config.trunk_widths):
        conv_op, s = conv(s, c_in, width, 6, 2)
        pool_op, s = pool(s, width, 2)
        units.append(Unit(trunk_unit(layer), (conv_op, pool_op)))
        head = [pool(s, width, s)[0]]
        n_in = width + n_tasks
        for hidden in config.head_hidden:
            head.append(linear(n_in, hidden))
            n_in = hidden
        head.append(linear(n_in, 2 * env.action_dim))
        units.append(Unit(head_unit(layer), tuple(head)))
        c_in = width
    return catalog(units)


def depth_units(depth: int) -> dict[str, int]:
    """The low-level units one decision at ``depth`` (0-based) runs."""
    return {OVERHEAD: 1, **{trunk_unit(layer): 1 for layer in range(depth + 1)}, head_unit(depth): 1}


def executed_fractions(units: UnitCatalog, depths: int) -> tuple[float, ...]:
    """Per depth, the share of the full low-level network's MACs (all layers, the last head) it runs."""
    macs = [sum(units[name].macs * n for name, n in depth_units(d).items()) for d in range(depths)]
    return tuple(m / macs[-1] for m in macs)


class RLAAPolicy:
    """The acting side of ``rlaa`` on one device (``device`` names its latency-table row, nothing else)."""

    name = "rlaa"

    def __init__(self, env: EnvSpec, net: ModularNetConfig, rlaa: RLAAConfig, device: str, seed: int = 0) -> None:
        if env.pixels and net.image_size != env.image_size:
            raise ConfigError(
                f"net.image_size = {net.image_size} differs from the observation's {env.image_size} px: "
                f"set --net.image-size {env.image_size}"
            )
        self.network = RLAANetwork(env, rlaa)
        self.config, self.device, self.depths = rlaa, device, rlaa.depths
        self.row = device_index(device)
        self.units = rlaa_units(env, net.image_size, rlaa)
        self.fractions = executed_fractions(self.units, self.depths)
        self.rng = np.random.default_rng([seed, 0x11AA])  # depths drawn while the table samples, and picks
        self._selection = MappingProxyType({HIGH_LEVEL: 1})
        self._base = tuple(MappingProxyType(depth_units(d)) for d in range(self.depths))

    def smallest_units(self) -> dict[str, dict[str, int]]:
        """The high-level policy and depth 1."""
        return {"selection": dict(self._selection), "base": dict(self._base[0])}

    def choose(self, logits: torch.Tensor, constraint_ms: float, deterministic: bool) -> int:
        """The depth (0-based) to run given the high-level logits (D,) and the step's constraint."""
        table = self.network.latency
        if math.isinf(constraint_ms):  # no deadline: the full network
            return self.depths - 1
        if not bool(table.fitted[self.row]):  # sampling: every depth, so the table learns them all
            return int(self.rng.integers(0, self.depths))
        if self.config.fit_mask:
            rows = slice(self.row, self.row + 1)
            allowed = allowed_depths(table.bound_ms[rows], torch.tensor([constraint_ms]), table.fitted[rows])[0]
            logits = logits.masked_fill(~allowed, -torch.inf)
        if deterministic:
            return int(logits.argmax())
        probs = torch.softmax(logits.double(), -1).numpy()
        return int(self.rng.choice(self.depths, p=probs / probs.sum()))

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        return self.act_batch(obs[None], np.array([constraint_ms]), deterministic, mean_action)[0]

    @torch.inference_mode()
    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """The high-level policy in one forward, each row's depth chosen as alone (in row order),
        then the low-level network once per depth any row runs (see
        :func:`modec.policies.base.act_batch`)."""
        n = len(obs)
        x = torch.from_numpy(np.ascontiguousarray(obs))
        constraints = [float(c) for c in constraints_ms]
        t0 = time.perf_counter()
        bounds = self.network.latency.bound_ms[self.row][None].expand(n, -1)
        logits = self.network.high(x, depth_features(bounds, torch.tensor(constraints)))
        depths = [self.choose(logits[row], c, deterministic) for row, c in enumerate(constraints)]
        fitted = bool(self.network.latency.fitted[self.row])
        t1 = time.perf_counter()
        actions = actions_by_option(self.network.low, x, depths, deterministic or mean_action)
        t2 = time.perf_counter()
        wall = {"selection": (t1 - t0) * 1e3 / n, "base": (t2 - t1) * 1e3 / n}
        out = []
        for action, depth, c in zip(actions, depths, constraints, strict=True):
            trace = ExecutionTrace(
                units={"selection": self._selection, "base": self._base[depth]},
                wall_ms=wall,
                catalog=self.units,
                executed_fraction=self.fractions[depth],
            )
            sampled = not math.isinf(c) and not fitted  # the depth was drawn while the table samples
            executed: ExecutedColumns = {"depth_option": np.int8(depth), "depth_sampled": np.bool_(sampled)}
            out.append(PolicyOutput(action=action, trace=trace, executed=executed))
        return out


__all__ = ["RLAAPolicy", "depth_units", "executed_fractions", "head_unit", "rlaa_units", "trunk_unit"]
