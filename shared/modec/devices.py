"""Device emulation (DESIGN decision 3): how long would what just ran take on this device?

The actor really runs the policy on the host CPU; a profile then charges latency for exactly the
units the policy executed, from a calibrated cost table, plus per-inference overhead and seeded
heavy-tailed jitter. The ``host`` profile charges the real measured wall time instead.

Calibration (Jetson AGX Orin is the reference, factor 1.0), from the seed's Table A.12 and A.13,
for the seed's *pixel* network whichever observation configuration runs on the host:

* module selection network 2.45 ms and device adapter 0.50 ms (A.12: 2.43-2.50 ms and 0.50 ms);
* base network 12.0 ms with all 16 modules executed (A.12 tops out at 11.64 ms at a 16 ms
  constraint, where the selector still leaves a module or so out). It splits into 0.30 ms
  per-inference overhead (launch, copies), 1.90 ms that always runs (state encoder 0.90, task
  encoder 0.10, routing network 0.60, actor head 0.30) and 9.80 ms of modules. Each module costs
  0.30 ms of kernel-launch-bound time plus a share of 5.0 ms proportional to its conv FLOPs
  (layer 1 at ~30x30x64->128, layer 2 ~15x15x128->128, layer 3 ~7x7x128->256, layer 4
  ~3x3x256->256: FLOP ratio 7.4 : 3.7 : 1.6 : 0.6), so 0.995 / 0.648 / 0.451 / 0.356 ms a module.
  With this table 4.9 ms (A.12 at 8 ms) buys the fixed part and 4 to 5 modules, and 11.64 ms
  (A.12 at 16 ms) is exactly the full network less one layer-4 module.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from modec.errors import ConfigError

COMPONENTS = ("encoder", "selection", "adapter", "base")
"""Components of decision latency (DESIGN decision 4), in the order they run."""

# Orin milliseconds per executed unit. A unit is one call of a topology element.
ORIN_UNIT_MS: Mapping[str, float] = MappingProxyType(
    {
        "overhead": 0.30,
        "state_encoder": 0.90,
        "task_encoder": 0.10,
        "routing": 0.60,
        "actor_head": 0.30,
        "module.l1": 0.995,
        "module.l2": 0.648,
        "module.l3": 0.451,
        "module.l4": 0.356,
        "selection_network": 2.45,
        "device_adapter": 0.50,
        # Seed-002 style frozen pixel encoder run on the device (conv 6x6/2 64, conv 6x6/2 128, fc).
        "pixel_encoder": 1.40,
    }
)


@dataclass(frozen=True)
class ExecutionTrace:
    """What a policy executed for one decision.

    ``units[component][unit]`` counts executed topology units per latency component;
    ``wall_ms[component]`` is the measured host wall time of that component;
    ``executed_fraction`` is the share of the optional network that ran (1.0 = full network).
    """

    units: Mapping[str, Mapping[str, int]]
    wall_ms: Mapping[str, float]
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
    unit_ms: Mapping[str, float] = field(default_factory=lambda: ORIN_UNIT_MS, hash=False)

    def unit_cost_ms(self, unit: str) -> float:
        try:
            return self.unit_ms[unit] * self.factor
        except KeyError:
            raise ConfigError(f"device {self.name!r} has no cost for unit {unit!r}") from None

    def charge(self, trace: ExecutionTrace, rng: np.random.Generator) -> LatencyBreakdown:
        """The one latency charge: what ``trace`` would take on this device, in ms."""
        if self.measured:
            return LatencyBreakdown(**{f"{c}_ms": float(trace.wall_ms.get(c, 0.0)) for c in COMPONENTS})
        noise = self.jitter.factor(rng)
        charged = {
            f"{component}_ms": noise
            * sum(self.unit_cost_ms(unit) * count for unit, count in trace.units.get(component, {}).items())
            for component in COMPONENTS
        }
        return LatencyBreakdown(**charged)

    def nominal_ms(self, units: Mapping[str, Mapping[str, int]]) -> float:
        """Noise-free latency of a unit count (used to calibrate budgets and adapters)."""
        return sum(self.unit_cost_ms(u) * n for comp in units.values() for u, n in comp.items())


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
    """The deadline rule (DESIGN decision 4), the only place it lives.

    A decision that takes longer than the step's constraint misses its deadline: the environment
    receives the previous action (zero-order hold) instead. Returns (action to execute, missed).
    """
    missed = latency_ms > constraint_ms
    return (previous_action if missed else action), missed
