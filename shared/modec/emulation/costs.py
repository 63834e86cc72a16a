"""What a unit of a network costs to run, from its shape (docs/design.md, decision 3).

A policy executes *units* (a module of a layer, the routing network, a width slice, a depth);
each unit is a short sequence of :class:`Op` (a convolution, a linear layer, a pooling, a
mixing of module outputs, a softmax) whose multiply-accumulate count follows from the shapes it
computes. A device's :class:`CostModel` turns ops into milliseconds:

    cost(unit) = calls * call_ms + readbacks * readback_ms
                 + sum over its ops of (launch_ms + MACs * ms_per_mmac / 1e6)

``call_ms`` is the per-inference overhead of invoking a network on the accelerator (input upload,
synchronisation), ``readback_ms`` what it costs when the host must have an invocation's result
before it can go on (a selector's mask decides which modules to launch), ``launch_ms`` the
launch-bound time every op pays at batch 1, ``ms_per_mmac`` the arithmetic. Units that run on
the device's CPU (the tiny device adapter) pay ``cpu_call_ms`` and ``cpu_ms_per_mmac`` instead.
Each unit is charged as its twin in the seed's *pixel* network, whichever observation
configuration runs on the host, so the timing problem stays the paper's.

The pixel twins' convolutions are padded "same" style: stride 1 keeps the map size, stride s
divides it by s (a 6x6 stride-2 convolution takes 64 px to 32), and a 2x2 pool halves it.
Without padding a 64 px input has no spatial extent left by the seed's fourth modular layer.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Literal

Kind = Literal["conv", "linear", "pool", "mix", "softmax", "mul"]
Engine = Literal["accelerator", "cpu"]


@dataclass(frozen=True)
class Op:
    """One kernel: what it is and how many multiply-accumulates it does."""

    kind: Kind
    macs: int
    shape: str = ""  # human-readable, e.g. "conv 6x6/2 3->64 @32x32"


@dataclass(frozen=True)
class Unit:
    """An element of a topology that a policy executes as a whole, possibly many times."""

    name: str
    ops: tuple[Op, ...] = ()
    calls: int = 0  # network invocations it stands for (the per-inference overhead)
    readbacks: int = 0  # results the host waits for before it can go on
    engine: Engine = "accelerator"

    @property
    def macs(self) -> int:
        return sum(op.macs for op in self.ops)


UnitCatalog = Mapping[str, Unit]
"""A policy's units by name: what its execution traces count."""


def catalog(units: Iterable[Unit]) -> UnitCatalog:
    return MappingProxyType({u.name: u for u in units})


@dataclass(frozen=True)
class CostModel:
    """Milliseconds per op on one device (Orin's calibration below; other devices scale it)."""

    launch_ms: float
    ms_per_mmac: float
    call_ms: float
    readback_ms: float
    cpu_call_ms: float
    cpu_ms_per_mmac: float = 0.0
    _cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    def unit_ms(self, unit: Unit) -> float:
        if unit.engine == "cpu":
            return unit.calls * self.cpu_call_ms + unit.macs * self.cpu_ms_per_mmac / 1e6
        ops = sum(self.launch_ms + op.macs * self.ms_per_mmac / 1e6 for op in unit.ops)
        return unit.calls * self.call_ms + unit.readbacks * self.readback_ms + ops

    def prices(self, units: UnitCatalog) -> Mapping[str, float]:
        """Milliseconds per unit of a catalog (computed once per catalog)."""
        key = id(units)
        cached = self._cache.get(key)
        if cached is None or cached[0] is not units:
            cached = self._cache[key] = (units, {name: self.unit_ms(u) for name, u in units.items()})
        return cached[1]


# --------------------------------------------------------------------------------- shapes
def conv_out(size: int, kernel: int, stride: int) -> int:
    """Output size of a padded convolution (see the module doc): stride 1 keeps the size,
    stride s divides it by s (rounding up)."""
    return -(-size // stride)


def pool_out(size: int, window: int) -> int:
    """A max/avg-pool of ``window`` with stride ``window``; never below 1 px."""
    return max(1, size // window)


def conv(size_in: int, c_in: int, c_out: int, kernel: int, stride: int) -> tuple[Op, int]:
    """A convolution on a ``size_in`` square map: the op and the output size."""
    out = conv_out(size_in, kernel, stride)
    op = Op(
        "conv",
        out * out * c_out * c_in * kernel * kernel,
        f"conv {kernel}x{kernel}/{stride} {c_in}->{c_out} @{out}x{out}",
    )
    return op, out


def pool(size_in: int, channels: int, window: int) -> tuple[Op, int]:
    out = pool_out(size_in, window)
    return Op("pool", 0, f"pool {window}x{window} {channels}ch @{out}x{out}"), out


def linear(n_in: int, n_out: int) -> Op:
    return Op("linear", n_in * n_out, f"fc {n_in}->{n_out}")


def mix(sources: int, elements: int) -> Op:
    """A routing-weighted sum of ``sources`` module outputs of ``elements`` values each."""
    return Op("mix", sources * elements, f"mix {sources} x {elements}")
