"""Bounded memory for figures of a run of any length."""

from __future__ import annotations

from collections import OrderedDict
from typing import Generic, TypeVar

import numpy as np

K = TypeVar("K")
V = TypeVar("V")


class Reservoir:
    """A uniform sample of at most ``capacity`` values of a stream (Vitter's algorithm R), seeded:
    the percentiles of a run of any length in bounded memory, exact while the run is shorter."""

    def __init__(self, capacity: int = 100_000, seed: int = 0) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._values = np.empty(capacity, dtype=np.float64)
        self._rng = np.random.default_rng(seed)
        self.count = 0  # values offered

    def add(self, value: float) -> None:
        capacity = len(self._values)
        if self.count < capacity:
            self._values[self.count] = value
        else:
            slot = int(self._rng.integers(0, self.count + 1))
            if slot < capacity:
                self._values[slot] = value
        self.count += 1

    def values(self) -> np.ndarray:
        return self._values[: min(self.count, len(self._values))]

    def __len__(self) -> int:
        return min(self.count, len(self._values))


class Recent(OrderedDict, Generic[K, V]):
    """A dict that keeps only its ``limit`` newest keys (per-version logs of a long run)."""

    def __init__(self, limit: int = 1000) -> None:
        super().__init__()
        self.limit = limit

    def __setitem__(self, key: K, value: V) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        while len(self) > self.limit:
            self.popitem(last=False)
