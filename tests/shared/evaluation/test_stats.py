"""modec.stats: Wilson intervals of one cell, bootstrap intervals of means, on known inputs."""

from __future__ import annotations

import numpy as np
import pytest

from modec.stats import Estimate, mean_over_cells, mean_over_runs, proportion, wilson


def test_wilson_of_known_counts() -> None:
    assert wilson(7, 10) == pytest.approx((0.3968, 0.8922), abs=1e-4)
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)  # no success is not "0% for sure"
    lo, hi = wilson(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0)
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson(11, 10)
    cell = proportion([True] * 7 + [False] * 3)
    assert (cell.value, cell.n) == (0.7, 10) and cell.text() == "70.0% [39.7, 89.2] (10)"
    assert cell.as_dict() == {"success": 0.7, "success_lo": 0.3968, "success_hi": 0.8922, "episodes": 10}


def test_a_mean_over_cells_contains_its_estimate_and_shrinks_with_more_episodes() -> None:
    cells = [[1, 0, 1, 1, 0, 0, 1, 0, 1, 1], [0] * 10, [1] * 5 + [0] * 5]
    small = mean_over_cells(cells)
    assert small.value == pytest.approx((0.6 + 0.0 + 0.5) / 3) and small.n == 30
    assert small.lo < small.value < small.hi
    assert mean_over_cells(cells) == small  # seeded: the same interval every time
    large = mean_over_cells([c * 10 for c in cells])  # the same shares on 10x the episodes
    assert large.value == pytest.approx(small.value) and large.n == 300
    assert large.lo < large.value < large.hi and large.hi - large.lo < 0.5 * (small.hi - small.lo)
    # cells may hold different numbers of episodes; a single cell works too
    ragged = mean_over_cells([[1, 1, 0], [0] * 7])
    assert ragged.value == pytest.approx(1 / 3) and ragged.n == 10 and ragged.lo < ragged.value < ragged.hi
    assert mean_over_cells([[1, 0, 1, 0, 0]]) == proportion([1, 0, 1, 0, 0])  # one cell: its Wilson interval
    # numpy's global generator is left as it was
    np.random.seed(5)
    before = np.random.get_state()[1].copy()
    mean_over_cells(cells)
    assert (np.random.get_state()[1] == before).all()
    with pytest.raises(ValueError):
        mean_over_cells([[1], []])


def test_a_mean_over_runs_resamples_runs_within_cells() -> None:
    scores = [[0.2, 0.5], [0.4, 0.1], [0.3, 0.9]]  # 3 runs x 2 cells
    runs = mean_over_runs(scores)
    assert runs.value == pytest.approx(0.4) and runs.n == 3 and runs.lo < runs.value < runs.hi
    more = mean_over_runs(scores * 4)  # 12 runs spread the same way
    assert more.hi - more.lo < runs.hi - runs.lo
    alone = mean_over_runs([[0.2, 0.5]])
    assert alone == Estimate(0.35, 0.35, 0.35, 1)  # one run: nothing to resample
    with pytest.raises(ValueError):
        mean_over_runs([])
