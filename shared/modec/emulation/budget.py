"""Inference-time constraints (docs/design.md, decision 5): a budget spec per device or actor.

A spec is one of (:func:`parse_spec`):

* a preset name: every row of the seed's Table A.13 (``orin-10-2`` ... ``xavier-21-4``), Nano
  (the Xavier rows scaled by the Nano/Xavier factor 2 of ``modec.emulation.devices``: ``nano-36-8``), and
  ``host-<fraction>-<std>`` (fractions of the host's measured full-network latency);
* ``normal:MEAN:STD[:LOW:HIGH]`` in ms: Normal(MEAN, STD) clipped to [LOW, HIGH]. The seed gives
  no clip range; ours is MEAN - 2 STD to MEAN + 2 STD unless LOW and HIGH are given;
* ``fixed:MS``: every step the same constraint (Table A.12 uses 8, 10, 12, 14, 16 ms);
* ``uniform:LOW:HIGH``: uniform in [LOW, HIGH];
* ``trace:PATH``: a text file of one constraint in ms per line (blank lines and ``#`` comments
  skipped), replayed in order, one value per step or per episode (``--resample``), looping.

The numbers of ``normal``, ``fixed`` and ``uniform`` may all end in ``x`` instead: fractions of
the device's full-network latency (``normal:0.9x:0.1x`` on ``host``). Every constraint is at
least 0.1 ms.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from modec.errors import ConfigError

MIN_CONSTRAINT_MS = 0.1


class ConstraintDistribution(BaseModel):
    """Normal(mean, std) clipped to [low, high], in ms or (``relative``) in full-latency units."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    mean: float = Field(gt=0, description="mean constraint (ms, or fraction of full latency)")
    std: float = Field(ge=0, description="standard deviation, same unit as mean")
    low: float | None = Field(default=None, description="lower clip; default mean - 2 std")
    high: float | None = Field(default=None, description="upper clip; default mean + 2 std")
    relative: bool = Field(default=False, description="values are fractions of full latency")

    @model_validator(mode="after")
    def _range(self) -> ConstraintDistribution:
        if self.bounds()[0] > self.bounds()[1]:
            raise ValueError(f"low {self.low} is above high {self.high}")
        return self

    def bounds(self) -> tuple[float, float]:
        low = self.mean - 2 * self.std if self.low is None else self.low
        high = self.mean + 2 * self.std if self.high is None else self.high
        return low, high

    def sample(self, rng: np.random.Generator, n: int, full_latency_ms: float) -> np.ndarray:
        """``n`` constraints in ms, float32."""
        low, high = self.bounds()
        values = np.clip(rng.normal(self.mean, self.std, size=n), low, high)
        return _in_ms(values, self.relative, full_latency_ms)

    def block(self, rng: np.random.Generator, index: int, size: int, full_latency_ms: float) -> np.ndarray:
        return self.sample(rng, size, full_latency_ms)


def _in_ms(values: np.ndarray, relative: bool, full_latency_ms: float) -> np.ndarray:
    if relative:
        values = values * full_latency_ms
    return np.maximum(values, MIN_CONSTRAINT_MS).astype(np.float32)


class Constraint(Protocol):
    """A source of constraints: block ``index`` of ``size`` samples, from its own generator."""

    def block(self, rng: np.random.Generator, index: int, size: int, full_latency_ms: float) -> np.ndarray: ...


@dataclass(frozen=True)
class FixedConstraint:
    """The same constraint every step (ms, or a fraction of full latency)."""

    value: float
    relative: bool = False

    def block(self, rng: np.random.Generator, index: int, size: int, full_latency_ms: float) -> np.ndarray:
        return _in_ms(np.full(size, self.value), self.relative, full_latency_ms)


@dataclass(frozen=True)
class UniformConstraint:
    """Uniform in [low, high] (ms, or fractions of full latency)."""

    low: float
    high: float
    relative: bool = False

    def block(self, rng: np.random.Generator, index: int, size: int, full_latency_ms: float) -> np.ndarray:
        return _in_ms(rng.uniform(self.low, self.high, size=size), self.relative, full_latency_ms)


@dataclass(frozen=True)
class TraceConstraint:
    """A recorded sequence of constraints in ms, replayed in order and looping."""

    path: str
    values: tuple[float, ...]

    def block(self, rng: np.random.Generator, index: int, size: int, full_latency_ms: float) -> np.ndarray:
        positions = (index * size + np.arange(size)) % len(self.values)
        return _in_ms(np.asarray(self.values)[positions], False, full_latency_ms)


def _absolute(device: str, rows: Sequence[tuple[float, float]]) -> dict[str, ConstraintDistribution]:
    return {f"{device}-{m:g}-{s:g}": ConstraintDistribution(mean=m, std=s) for m, s in rows}


_XAVIER_ROWS = [(15, 4), (18, 1.5), (18, 4), (18, 6), (21, 4)]
PRESETS: Mapping[str, ConstraintDistribution] = MappingProxyType(
    {
        **_absolute("orin", [(10, 2), (12, 1), (12, 2), (12, 4), (14, 2)]),
        **_absolute("xavier", _XAVIER_ROWS),
        **_absolute("nano", [(2 * m, 2 * s) for m, s in _XAVIER_ROWS]),
        **{
            f"host-{m:g}-{s:g}": ConstraintDistribution(mean=m, std=s, relative=True)
            for m, s in [(0.8, 0.1), (0.9, 0.1), (1.0, 0.1), (1.2, 0.2)]
        },
    }
)

DEFAULT_PRESET_BY_DEVICE: Mapping[str, str] = MappingProxyType(
    {"orin": "orin-12-2", "xavier": "xavier-18-4", "nano": "nano-36-8", "host": "host-1-0.1"}
)


def get_preset(name: str) -> ConstraintDistribution:
    """The preset called ``name``; ConfigError listing the known ones otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown budget preset {name!r}; choose one of {', '.join(PRESETS)}") from None


ACCEPTED_FORMS = (
    "a preset name (" + ", ".join(PRESETS) + "), normal:MEAN:STD[:LOW:HIGH] (ms; clipped to LOW..HIGH, "
    "by default MEAN-2STD..MEAN+2STD), fixed:MS, uniform:LOW:HIGH, or trace:PATH (a file of one "
    "constraint in ms per line, replayed in order, looping); numbers of normal, fixed and uniform may "
    "all end in x for fractions of the device's full-network latency, e.g. normal:0.9x:0.1x"
)


def _numbers(spec: str, kind: str, parts: list[str], counts: tuple[int, ...]) -> tuple[list[float], bool]:
    if len(parts) not in counts:
        shapes = {"normal": "MEAN:STD[:LOW:HIGH]", "fixed": "MS", "uniform": "LOW:HIGH"}
        raise ConfigError(f"budget spec {spec!r}: {kind} takes {shapes[kind]}; accepted: {ACCEPTED_FORMS}")
    relative = [p.strip().lower().endswith("x") for p in parts]
    if any(relative) and not all(relative):
        raise ConfigError(
            f"budget spec {spec!r} mixes ms and fractions (x): give every number in ms or every one with x"
        )
    try:
        values = [float(p.strip()[:-1] if relative[0] else p) for p in parts]
    except ValueError:
        raise ConfigError(f"budget spec {spec!r} has a number that is not one; accepted: {ACCEPTED_FORMS}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"budget spec {spec!r}: numbers must be finite")
    return values, relative[0]


def read_trace(spec: str, path: str) -> TraceConstraint:
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ConfigError(f"budget spec {spec!r}: cannot read the trace: {exc.strerror or exc}") from None
    values = []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            raise ConfigError(f"budget spec {spec!r}: line {number} of {path} is {line!r}, not a constraint in ms > 0")
        values.append(value)
    if not values:
        raise ConfigError(f"budget spec {spec!r}: {path} holds no constraint")
    return TraceConstraint(path, tuple(values))


def parse_spec(spec: str) -> Constraint:
    """The constraint a budget spec describes (module doc); ConfigError showing the accepted forms."""
    text = spec.strip()
    if text in PRESETS:
        return PRESETS[text]
    kind, sep, rest = text.partition(":")
    kind = kind.lower()
    if not sep or kind not in ("normal", "fixed", "uniform", "trace") or not rest:
        raise ConfigError(f"unknown budget spec {spec!r}; accepted: {ACCEPTED_FORMS}")
    if kind == "trace":
        return read_trace(spec, rest)
    parts = rest.split(":")
    try:
        if kind == "normal":
            values, relative = _numbers(spec, kind, parts, (2, 4))
            low, high = values[2:] if len(values) == 4 else (None, None)
            return ConstraintDistribution(mean=values[0], std=values[1], low=low, high=high, relative=relative)
        if kind == "fixed":
            (value,), relative = _numbers(spec, kind, parts, (1,))
            if value <= 0:
                raise ConfigError(f"budget spec {spec!r}: the constraint must be > 0")
            return FixedConstraint(value, relative)
        (low, high), relative = _numbers(spec, kind, parts, (2,))
        if not 0 < low <= high:
            raise ConfigError(f"budget spec {spec!r}: need 0 < LOW <= HIGH")
        return UniformConstraint(low, high, relative)
    except ValidationError as exc:
        raise ConfigError(f"budget spec {spec!r}: {exc.errors()[0]['msg']}; accepted: {ACCEPTED_FORMS}") from None


Resample = Literal["step", "episode"]


class ConstraintStream:
    """One actor's reproducible constraints: sample ``seq`` is a pure function of (seed, actor, seq).

    Samples are drawn in fixed blocks, each from its own generator, so any range can be asked for
    again (a retried request gets the same values) without keeping history.
    """

    BLOCK = 256

    def __init__(self, distribution: Constraint, seed: int, actor_id: str) -> None:
        self.distribution = distribution
        # fixed-length entropy: a digest of the id, so no two ids (e.g. "1" and "10") share blocks
        self._key = [seed, int.from_bytes(hashlib.sha256(actor_id.encode()).digest()[:8], "little")]

    def _block(self, index: int, full_latency_ms: float) -> np.ndarray:
        rng = np.random.default_rng([*self._key, index])
        return self.distribution.block(rng, index, self.BLOCK, full_latency_ms)

    def take(self, start_seq: int, count: int, full_latency_ms: float) -> np.ndarray:
        """Samples ``start_seq .. start_seq + count - 1`` in ms, float32."""
        first, last = start_seq // self.BLOCK, (start_seq + count - 1) // self.BLOCK
        blocks = np.concatenate([self._block(i, full_latency_ms) for i in range(first, last + 1)])
        offset = start_seq - first * self.BLOCK
        return blocks[offset : offset + count]
