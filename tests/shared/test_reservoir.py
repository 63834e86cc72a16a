"""modec.reservoir: bounded figures for runs of any length."""

from __future__ import annotations

import numpy as np

from modec.reservoir import Recent, Reservoir


def test_a_short_stream_is_kept_whole_and_a_long_one_sampled_uniformly() -> None:
    short = Reservoir(capacity=100)
    for v in range(50):
        short.add(v)
    assert short.values().tolist() == list(range(50))
    long = Reservoir(capacity=1000, seed=3)
    for v in range(100_000):
        long.add(v)
    values = long.values()
    assert len(long) == 1000 and long.count == 100_000
    # uniform over the whole stream: as many early as late values, within sampling noise
    assert abs(np.median(values) - 50_000) < 5_000 and values.min() < 5_000 and values.max() > 95_000


def test_recent_keeps_only_the_newest_keys() -> None:
    recent: Recent[int, float] = Recent(limit=3)
    for version in range(10):
        recent[version] = version / 10
    assert list(recent) == [7, 8, 9] and recent[9] == 0.9
