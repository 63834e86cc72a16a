"""The uncertainty of a success figure: a 95% interval and the number of episodes behind it.

- one cell (a proportion of episodes): the Wilson score interval
  (``statsmodels.stats.proportion.proportion_confint(method="wilson")``), which stays inside [0, 1]
  and is not empty at 0 or n successes;
- a mean over cells within a run: a stratified bootstrap, the cells the strata and each cell's
  episodes the resampled units (``rliable``'s ``StratifiedIndependentBootstrap``, so cells may hold
  different numbers of episodes); over one cell, that cell's Wilson interval;
- a mean over runs (several training runs of one policy): a stratified bootstrap, the runs the
  resampled units within each cell (``rliable``'s ``StratifiedBootstrap`` on runs x cells); the
  interquartile mean (``rliable.metrics.aggregate_iqm``) likewise;
- a ratio of two means over the same runs (retained success: a constrained cell over the
  unconstrained one): the runs resampled whole, so each run's two figures stay paired;
- the probability that one policy's run beats another's (``rliable.metrics.probability_of_improvement``,
  Mann-Whitney's U per task or cell, averaged): each policy's runs resampled independently
  (``StratifiedIndependentBootstrap``).

Bootstraps take the percentile interval of ``BOOTSTRAP_REPS`` resamples. rliable draws its indices from
numpy's global generator whatever ``random_state`` it is given, so it runs seeded by
``BOOTSTRAP_SEED`` with the global state put back afterwards: the same inputs give the same
interval, and a report is reproducible. When every resample gives the same mean (every episode
failed or every one succeeded, or one run alone) the interval is that mean alone: the cells' Wilson
intervals say more then. rliable, arch and statsmodels take seconds to import, so they are imported on first use.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from modec import global_rng

CONFIDENCE = 0.95
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0


@dataclass(frozen=True)
class Estimate:
    """A success figure: its point value, its 95% interval and what it rests on (``n``: episodes,
    or runs for a mean over runs)."""

    value: float
    lo: float
    hi: float
    n: int

    def as_dict(self, prefix: str = "success", count: str = "episodes") -> dict[str, Any]:
        return {
            prefix: round(self.value, 4),
            f"{prefix}_lo": round(self.lo, 4),
            f"{prefix}_hi": round(self.hi, 4),
            count: self.n,
        }

    def interval(self, count: str | None = "runs") -> dict[str, Any]:
        """``{"value", "lo", "hi"}`` rounded to 4 places, and ``n`` under ``count`` (None: without it)."""
        figures: dict[str, Any] = {"value": round(self.value, 4), "lo": round(self.lo, 4), "hi": round(self.hi, 4)}
        return figures if count is None else {**figures, count: self.n}

    def text(self) -> str:
        """``"70.0% [39.7, 89.2] (10)"``: percent, interval, n."""
        return f"{100 * self.value:.1f}% [{100 * self.lo:.1f}, {100 * self.hi:.1f}] ({self.n})"


def wilson(successes: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval of ``successes`` of ``n``; (0, 1) for no episode at all."""
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n], got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    from statsmodels.stats.proportion import proportion_confint

    lo, hi = proportion_confint(successes, n, alpha=1 - CONFIDENCE, method="wilson")
    return float(max(lo, 0.0)), float(min(hi, 1.0))


def proportion(outcomes: Sequence[bool | int | float]) -> Estimate:
    """The share of successful episodes of one cell, with its Wilson interval."""
    n, k = len(outcomes), int(sum(bool(o) for o in outcomes))
    lo, hi = wilson(k, n)
    return Estimate(k / n if n else 0.0, lo, hi, n)


def _bootstrap(scores: Any, func: Any, reps: int, seed: int) -> tuple[float, float, float]:
    from rliable import library as rly

    absl = logging.getLogger("absl")  # rliable logs "Calculating estimates for ..." at INFO every call
    level = absl.level
    absl.setLevel(logging.WARNING)
    try:
        # rliable's resampling indices come from the global generator
        with global_rng.seeded(seed), warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # arch's notice about random_state, not passed here
            points, intervals = rly.get_interval_estimates(
                {"x": scores}, func, reps=reps, confidence_interval_size=CONFIDENCE
            )
    finally:
        absl.setLevel(level)
    lo, hi = np.asarray(intervals["x"], dtype=np.float64).reshape(2)
    return float(np.asarray(points["x"]).reshape(-1)[0]), float(lo), float(hi)


def mean_over_cells(
    cells: Sequence[Sequence[bool | int | float]], reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> Estimate:
    """The mean over cells of each cell's success, with a bootstrap interval that resamples each
    cell's episodes within that cell (one cell: its Wilson interval). ``n`` is the episodes in all."""
    arrays = [np.asarray(c, dtype=np.float64).reshape(-1, 1) for c in cells]
    if not arrays or any(len(a) == 0 for a in arrays):
        raise ValueError("every cell needs at least one episode")

    def mean_of_means(*resampled: np.ndarray) -> np.ndarray:
        return np.array([np.mean([r.mean() for r in resampled])])

    if len(arrays) == 1:  # one cell is a proportion
        return proportion(list(arrays[0].reshape(-1)))
    value, lo, hi = _bootstrap(arrays, mean_of_means, reps, seed)
    return Estimate(value, min(lo, value), max(hi, value), sum(len(a) for a in arrays))


def mean_over_runs(scores: Any, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """The mean over runs and cells of ``scores`` (runs x cells: each run's success in each cell),
    with a bootstrap interval that resamples runs within each cell. ``n`` is the runs."""
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim != 2 or matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise ValueError(f"scores must be runs x cells with at least one of each, got shape {matrix.shape}")
    value, lo, hi = _bootstrap(matrix, lambda x: np.array([x.mean()]), reps, seed)
    return Estimate(value, min(lo, value), max(hi, value), matrix.shape[0])


def _matrix(scores: Any, name: str = "scores") -> np.ndarray:
    matrix = np.asarray(scores, dtype=np.float64)
    if matrix.ndim != 2 or matrix.shape[0] == 0 or matrix.shape[1] == 0:
        raise ValueError(f"{name} must be runs x cells with at least one of each, got shape {matrix.shape}")
    return matrix


def iqm_over_runs(scores: Any, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """The interquartile mean of ``scores`` (runs x cells, all pooled: rliable's IQM), with a
    bootstrap interval that resamples runs within each cell. ``n`` is the runs."""
    from rliable import metrics

    matrix = _matrix(scores)
    value, lo, hi = _bootstrap(matrix, lambda x: np.array([metrics.aggregate_iqm(x)]), reps, seed)
    return Estimate(value, min(lo, value), max(hi, value), matrix.shape[0])


def ratio_over_runs(
    numerator: Any, denominator: Any, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED
) -> Estimate:
    """``mean(numerator) / mean(denominator)`` (each runs x cells, the same runs in the same order),
    with a bootstrap interval that resamples whole runs, so a run's two figures stay together.
    A zero denominator gives 0 (nothing to retain). ``n`` is the runs."""
    top, bottom = _matrix(numerator, "numerator"), _matrix(denominator, "denominator")
    if top.shape[0] != bottom.shape[0]:
        raise ValueError(f"numerator and denominator need the same runs, got {top.shape[0]} and {bottom.shape[0]}")

    def ratio(index: np.ndarray) -> np.ndarray:
        rows = index.reshape(-1).astype(int)
        below = bottom[rows].mean()
        return np.array([top[rows].mean() / below if below > 0 else 0.0])

    runs = np.arange(top.shape[0], dtype=np.float64).reshape(-1, 1)  # resample run indices, one stratum
    value, lo, hi = _bootstrap(runs, ratio, reps, seed)
    return Estimate(value, min(lo, value), max(hi, value), top.shape[0])


def improvement_probability(x: Any, y: Any, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """P(a run of X scores above a run of Y), per cell (Mann-Whitney's U over the two sets of runs,
    ties half) and averaged over cells, as rliable's ``probability_of_improvement``; ``x`` and
    ``y`` are runs x cells (their runs need not match in number). The interval resamples each
    side's runs independently. ``n`` is the smaller number of runs."""
    from rliable import metrics

    left, right = _matrix(x, "x"), _matrix(y, "y")
    if left.shape[1] != right.shape[1]:
        raise ValueError(f"x and y need the same cells, got {left.shape[1]} and {right.shape[1]}")

    value = float(metrics.probability_of_improvement(left, right))
    _, lo, hi = _bootstrap((left, right), pairwise_improvement, reps, seed)
    return Estimate(value, min(lo, value), max(hi, value), min(left.shape[0], right.shape[0]))


def pairwise_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's ``probability_of_improvement`` (each cell's Mann-Whitney U over its pairs of runs,
    ties half, averaged over cells) in one numpy expression: the bootstrap calls it thousands of
    times, and scipy's test per cell took 8 ms a call here."""
    difference = x[:, None, :] - y[None, :, :]  # runs of x, runs of y, cells
    return np.array([((difference > 0) + 0.5 * (difference == 0)).mean(axis=(0, 1)).mean()])


__all__ = [
    "BOOTSTRAP_REPS",
    "BOOTSTRAP_SEED",
    "CONFIDENCE",
    "Estimate",
    "improvement_probability",
    "iqm_over_runs",
    "mean_over_cells",
    "mean_over_runs",
    "pairwise_improvement",
    "proportion",
    "ratio_over_runs",
    "wilson",
]
