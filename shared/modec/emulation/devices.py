"""Device emulation (docs/design.md, decision 3): how long would what just ran take on this device?

The actor really runs the policy on the host CPU; a profile then charges latency for exactly the
units the policy executed, each priced from its shape by the device's cost model
(:mod:`modec.emulation.costs`: per-invocation overhead, per-op launch time, time per multiply-accumulate),
plus seeded heavy-tailed jitter. The ``host`` profile charges the real measured wall time instead.

Calibration, on Jetson AGX Orin (factor 1.0), from the seed's Table A.12, for the seed's *pixel*
network at 64 x 64 whichever observation configuration runs on the host
(:func:`orin_cost_model`; the twins are :mod:`modec.emulation.twins`):

* the full base network (4 x 4 modules, 58 ops, 153 MMAC) costs 11.64 ms. A.12's 16 ms row reads
  as the full network: below it the base grows about 1.9 ms per 2 ms of constraint, so a selector
  that had anything left to add would have used the 1.36 ms the 16 ms row leaves unspent;
* A.12's base column is met by a nearly arithmetic-bound network: each op pays 0.008 ms of launch
  time, an invocation 0.10 ms, and the rest is 0.072 ms per MMAC (fitted: with these the most
  expensive module set that fits each row's constraint less selection and adapter is within
  0.15 ms of A.12's base column; launch-heavier models cannot fit the 8 ms row, whose 4.91 ms must
  still buy one module per layer). Module costs are then 1.38 / 0.71 / 0.37 / 0.20 ms for layers
  1 to 4 and the fixed part (overhead, encoders, routing, head) 1.02 ms. So at 8 ms the base's
  4.9 ms buys the one-module-per-layer minimum (3.68 ms) and at most five more of the cheap deep
  modules: the best set is 1, 1, 3, 4 modules (9 in all, 5.00 ms). The earlier hand table's note
  ("4 to 5 modules" for 4.9 ms, when its 5 modules cost at least 5.01 ms) no longer applies;
* Table A.3's selection network computes only 1.7 MMAC yet costs 2.45 ms: its cost is not its
  arithmetic. We charge it as an invocation whose mask must come back to the host before the base
  network can launch (``readback_ms``, the rest of the 2.45 ms): any selector run as a separate
  network on the accelerator pays it;
* the device adapter (a tiny MLP) runs on the device's CPU: 0.50 ms a call.

Xavier is 1.5x Orin (Table A.13's constraint ranges), Nano 3x Orin (see its profile's reason).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from modec.emulation.costs import CostModel, UnitCatalog
from modec.emulation.twins import adapter_unit, full_network_units, modular_base_units, selector_unit
from modec.errors import ConfigError
from modec.topology import ModularNetConfig

COMPONENTS = ("encoder", "selection", "adapter", "base")
"""Components of decision latency (docs/design.md, decision 4), in the order they run."""

A12_FULL_BASE_MS = 11.64
A12_SELECTION_MS = 2.45
A12_ADAPTER_MS = 0.50
ORIN_LAUNCH_MS = 0.008
ORIN_CALL_MS = 0.10
CPU_MS_PER_MMAC = 0.1  # an Arm core on small fc layers: ~10 GMAC/s; the adapter's 1k MACs are 0.1 us


@functools.cache
def orin_cost_model() -> CostModel:
    """Orin's cost model, fitted once on the seed's default pixel network (module doc)."""
    config = ModularNetConfig()
    units = modular_base_units(config, n_tasks=10, action_dim=4)
    counts = full_network_units(config)["base"]
    n_ops = sum(len(units[u].ops) * n for u, n in counts.items())
    macs = sum(units[u].macs * n for u, n in counts.items()) / 1e6
    ms_per_mmac = (A12_FULL_BASE_MS - ORIN_CALL_MS - n_ops * ORIN_LAUNCH_MS) / macs
    partial = CostModel(ORIN_LAUNCH_MS, ms_per_mmac, ORIN_CALL_MS, readback_ms=0.0, cpu_call_ms=0.0)
    readback = A12_SELECTION_MS - partial.unit_ms(selector_unit(config))
    adapter = adapter_unit()
    cpu_call = A12_ADAPTER_MS - adapter.macs * CPU_MS_PER_MMAC / 1e6
    return CostModel(ORIN_LAUNCH_MS, ms_per_mmac, ORIN_CALL_MS, readback, cpu_call, CPU_MS_PER_MMAC)


@dataclass(frozen=True)
class ExecutionTrace:
    """What a policy executed for one decision.

    ``units[component][unit]`` counts executed units (names of ``catalog``) per latency component;
    ``wall_ms[component]`` is the measured host wall time of that component;
    ``executed_fraction`` is the share of the optional network that ran (1.0 = full network).
    """

    units: Mapping[str, Mapping[str, int]]
    wall_ms: Mapping[str, float]
    catalog: UnitCatalog
    executed_fraction: float = 1.0


@dataclass(frozen=True)
class LatencyBreakdown:
    """Charged latency per component, in milliseconds."""

    encoder_ms: float = 0.0
    selection_ms: float = 0.0
    adapter_ms: float = 0.0
    base_ms: float = 0.0

    @property
    def total_ms(self) -> float:
        return self.encoder_ms + self.selection_ms + self.adapter_ms + self.base_ms

    def __add__(self, other: LatencyBreakdown) -> LatencyBreakdown:
        """Two charges of one decision (the frame's encoding and the policy), component by component."""
        return LatencyBreakdown(
            self.encoder_ms + other.encoder_ms,
            self.selection_ms + other.selection_ms,
            self.adapter_ms + other.adapter_ms,
            self.base_ms + other.base_ms,
        )

    def as_dict(self) -> dict[str, float]:
        return {
            "encoder": self.encoder_ms,
            "selection": self.selection_ms,
            "adapter": self.adapter_ms,
            "base": self.base_ms,
            "total": self.total_ms,
        }


@dataclass(frozen=True)
class Jitter:
    """Multiplicative log-normal noise plus rare heavy-tailed contention spikes."""

    sigma: float = 0.04
    spike_probability: float = 0.01
    spike_scale: float = 0.25
    spike_tail: float = 2.5  # Pareto shape: smaller = heavier tail

    def factor(self, rng: np.random.Generator) -> float:
        value = math.exp(rng.normal(0.0, self.sigma)) if self.sigma > 0 else 1.0
        if self.spike_probability > 0 and rng.random() < self.spike_probability:
            value += self.spike_scale * (1.0 + rng.pareto(self.spike_tail))
        return value


@dataclass(frozen=True)
class DeviceProfile:
    """A device: charges latency for executed units (modelled) or for wall time (``host``)."""

    name: str
    factor: float
    reason: str
    measured: bool = False
    jitter: Jitter = field(default_factory=Jitter)

    @property
    def cost_model(self) -> CostModel:
        return orin_cost_model()

    def unit_cost_ms(self, unit: str, catalog: UnitCatalog) -> float:
        """Nominal ms of one ``unit`` of ``catalog`` on this device."""
        try:
            return self.cost_model.prices(catalog)[unit] * self.factor
        except KeyError:
            raise ConfigError(f"device {self.name!r}: no unit {unit!r} in the policy's catalog") from None

    def _component_ms(self, units: Mapping[str, int], prices: Mapping[str, float]) -> float:
        try:
            return sum(prices[unit] * count for unit, count in units.items())
        except KeyError as exc:
            raise ConfigError(f"device {self.name!r}: no unit {exc.args[0]!r} in the policy's catalog") from None

    def charge(self, trace: ExecutionTrace, rng: np.random.Generator) -> LatencyBreakdown:
        """The one latency charge: what ``trace`` would take on this device, in ms."""
        if self.measured:
            return LatencyBreakdown(**{f"{c}_ms": float(trace.wall_ms.get(c, 0.0)) for c in COMPONENTS})
        noise = self.jitter.factor(rng) * self.factor
        prices = self.cost_model.prices(trace.catalog)
        charged = {f"{c}_ms": noise * self._component_ms(trace.units.get(c, {}), prices) for c in COMPONENTS}
        return LatencyBreakdown(**charged)

    def nominal_ms(self, units: Mapping[str, Mapping[str, int]], catalog: UnitCatalog) -> float:
        """Noise-free latency of a unit count (used to calibrate budgets and adapters)."""
        prices = self.cost_model.prices(catalog)
        return self.factor * sum(self._component_ms(comp, prices) for comp in units.values())


PROFILES: Mapping[str, DeviceProfile] = MappingProxyType(
    {
        "orin": DeviceProfile(
            name="orin",
            factor=1.0,
            reason="Jetson AGX Orin, the reference: the seed's Table A.12 was measured on it.",
        ),
        "xavier": DeviceProfile(
            name="xavier",
            factor=1.5,
            reason=(
                "Jetson Xavier NX: Table A.13 sets its constraints at 15-21 ms against Orin's "
                "10-14 ms for the same network, so 1.5x Orin."
            ),
        ),
        "nano": DeviceProfile(
            name="nano",
            factor=3.0,
            reason=(
                "Jetson Nano: 128 Maxwell cores at 0.92 GHz against Xavier NX's 384 Volta cores "
                "at 1.1 GHz is ~3.6x less raw throughput, but these small convs are partly "
                "launch-bound, which narrows the gap; we take 2x Xavier = 3x Orin."
            ),
            jitter=Jitter(sigma=0.06, spike_probability=0.02, spike_scale=0.3),
        ),
        "host": DeviceProfile(
            name="host",
            factor=1.0,
            reason="This machine: charges the real measured wall time of what ran.",
            measured=True,
        ),
    }
)


def get_profile(name: str) -> DeviceProfile:
    """The profile called ``name``; ConfigError listing the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown device {name!r}; choose one of {', '.join(PROFILES)}") from None


def device_index(name: str) -> int:
    """A device's position in :data:`PROFILES` (the replay's ``device_id``); ConfigError if unknown."""
    get_profile(name)
    return list(PROFILES).index(name)


def apply_deadline(
    action: np.ndarray, previous_action: np.ndarray, latency_ms: float, constraint_ms: float
) -> tuple[np.ndarray, bool]:
    """The deadline rule (docs/design.md, decision 4), the only place it lives.

    A decision that takes longer than the step's constraint misses its deadline: the environment
    receives the previous action (zero-order hold) instead. Returns (action to execute, missed).
    """
    missed = latency_ms > constraint_ms
    return (previous_action if missed else action), missed
