"""Inference-time constraints (DESIGN decision 5): Normal(mean, std) clipped to a range.

Presets: every row of the seed's Table A.13 (Orin, Xavier), Nano (the Xavier rows scaled by the
Nano/Xavier factor 2 of ``modec.devices``), and ``host`` presets given as fractions of the host's
measured full-network latency. Samples are clipped to mean +/- 2 std (Table A.13 gives no range).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from types import MappingProxyType
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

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
        if self.relative:
            values = values * full_latency_ms
        return np.maximum(values, MIN_CONSTRAINT_MS).astype(np.float32)


def _absolute(device: str, rows: list[tuple[float, float]]) -> dict[str, ConstraintDistribution]:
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


Resample = Literal["step", "episode"]


class ConstraintStream:
    """One actor's reproducible constraints: sample ``seq`` is a pure function of (seed, actor, seq).

    Samples are drawn in fixed blocks, each from its own generator, so any range can be asked for
    again (a retried request gets the same values) without keeping history.
    """

    BLOCK = 256

    def __init__(self, distribution: ConstraintDistribution, seed: int, actor_id: str) -> None:
        self.distribution = distribution
        # fixed-length entropy: a digest of the id, so no two ids (e.g. "1" and "10") share blocks
        self._key = [seed, int.from_bytes(hashlib.sha256(actor_id.encode()).digest()[:8], "little")]

    def _block(self, index: int, full_latency_ms: float) -> np.ndarray:
        rng = np.random.default_rng([*self._key, index])
        return self.distribution.sample(rng, self.BLOCK, full_latency_ms)

    def take(self, start_seq: int, count: int, full_latency_ms: float) -> np.ndarray:
        """Samples ``start_seq .. start_seq + count - 1`` in ms, float32."""
        first, last = start_seq // self.BLOCK, (start_seq + count - 1) // self.BLOCK
        blocks = np.concatenate([self._block(i, full_latency_ms) for i in range(first, last + 1)])
        offset = start_seq - first * self.BLOCK
        return blocks[offset : offset + count]
