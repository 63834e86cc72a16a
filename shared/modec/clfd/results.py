"""What continual training returns: every seed's error tensors, losses and sizes, and the seed's
continual-learning criteria computed from them (:class:`ClfdResult`)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from modec.clfd.config import ClfdConfig, config_to_dict
from modec.clfd.data import Task
from modec.clfd.hypernetworks import HypernetBase
from modec.clfd.metrics import accuracy_matrix, cl_summary, dtw_error
from modec.clfd.node import VectorField

if TYPE_CHECKING:
    from modec.clfd.training import PreparedTask


def _json_safe(x: Any) -> Any:
    """NaN -> None, +-inf -> "inf" / "-inf", arrays and tuples -> lists (strict JSON)."""
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float | np.floating):
        if math.isnan(x):
            return None
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        return float(x)
    return x


Array = NDArray[np.float64]

SPREAD_FACTOR = 1.5
"""A prediction of task l is accurate when its DTW error is at most SPREAD_FACTOR x the task's demonstration spread.

The seed gives no threshold (its ACC values are multiples of 1/2025, so threshold-based, seed Appendix B). The
spread of task l (:func:`demonstration_spread`) is the median over its demonstrations of the DTW error of the
mean demonstration against each: what one deterministic flow that ignores where a demonstration starts already
achieves, computed on the same evaluation grid. A fixed per-point threshold (Auddy et al. 2023a count a LASA
prediction accurate at a DTW error of 2191 for 1000 points, 2.191 units per point) does not carry over: on RoboTasks9
the spread alone is 1.9 to 3.6 units per point at stride 100 and 0.9 to 2.7 at stride 10, so such a threshold
marks some tasks unreachable and others easy. An explicit absolute threshold can still be passed to
:meth:`ClfdResult.accuracy`.
"""


def demonstration_spread(task: Task) -> float:
    """Median over demonstrations k of DTW(mean demonstration, demonstration k), positions, original units."""
    mean = task.positions.mean(axis=0)
    return float(np.median([dtw_error(mean, p) for p in task.positions]))


@dataclass(frozen=True)
class LossPoint:
    """One logged training step: the loss before that step's update, and its two terms."""

    iteration: int
    loss: float
    trajectory_loss: float
    regulariser: float


@dataclass
class TaskLog:
    """Training record of one task: iterations run, wall-clock seconds (training only) and the logged losses."""

    name: str
    iterations: int
    seconds: float
    curve: list[LossPoint]


@dataclass(eq=False)
class ClfdResult:
    """Outcome of :func:`train_continual` over the n tasks trained (fewer than given when stopped).

    Attributes:
        dtw_errors: (n, n, demos), ``[m, l, k]`` the DTW error of demonstration k of task l after training task m,
            NaN for l > m, in the data's position units (+inf for a diverged rollout).
        quaternion_errors: the same for orientations, radians (RoboTasks9), or None (LASA).
        logs: per task, iterations run, training seconds and loss curve.
        num_params: ``phi`` (hypernetwork weights, chunk embeddings included), ``task_embedding`` (size of one e_m)
            and ``target`` (generated parameters per task).
        model_sizes: |Phi| + (m + 1) |e| after each task, for MS (Auddy et al. 2023a).
        eval_points: time steps of every evaluated trajectory.
        spreads: per task trained, :func:`demonstration_spread` (for the default thresholds).
        hnet, target, tasks: the trained networks and the prepared tasks (for :meth:`save`; not in :meth:`to_json`).
    """

    config: ClfdConfig
    task_names: list[str]
    dataset: str
    dtw_errors: Array
    quaternion_errors: Array | None
    logs: list[TaskLog]
    num_params: dict[str, int]
    model_sizes: list[int]
    eval_points: int
    spreads: list[float]
    stopped: bool
    seed: int
    method: str
    hnet: HypernetBase = field(repr=False)
    target: VectorField = field(repr=False)
    tasks: list[PreparedTask] = field(repr=False)

    @property
    def train_seconds(self) -> list[float]:
        return [log.seconds for log in self.logs]

    def default_threshold(self) -> Array:
        """Per task: :data:`SPREAD_FACTOR` x its demonstration spread."""
        return SPREAD_FACTOR * np.asarray(self.spreads, dtype=np.float64)

    def _thresholds(self, threshold: float | Sequence[float] | Array | None) -> Array:
        thr = self.default_threshold() if threshold is None else np.asarray(threshold, dtype=np.float64)
        thr = np.broadcast_to(thr, (len(self.task_names),)).astype(np.float64)
        if not np.all(np.isfinite(thr)) or np.any(thr < 0):
            raise ValueError(f"thresholds must be finite and non-negative, got {thr}")
        return thr

    def accuracy(self, threshold: float | Sequence[float] | Array | None = None) -> Array:
        """Accuracy matrix (n, n) of the DTW errors (:func:`~modec.clfd.metrics.accuracy_matrix`), NaN above the
        diagonal. ``threshold``: one value for every task, one per task, or None for :meth:`default_threshold`.
        Diverged (+inf) rollouts count as inaccurate.
        """
        errors = np.where(np.isposinf(self.dtw_errors), np.finfo(np.float64).max, self.dtw_errors)
        return accuracy_matrix(errors, self._thresholds(threshold))

    def summary(self, threshold: float | Sequence[float] | Array | None = None, fs: float = 0.0) -> dict[str, float]:
        """The seed's Appendix B row (ACC, REM, MS, TE, FS, SSS, CL_sco, CL_stab); needs at least 2 tasks.

        ``fs``: this run's :func:`~modec.clfd.metrics.final_model_size` among the compared methods (0.0, the value
        of the largest, when compared with nothing). SSS is 1: hypernetworks store no samples.
        """
        if len(self.task_names) < 2:
            raise ValueError(f"the CL summary needs at least 2 trained tasks, got {len(self.task_names)}")
        return cl_summary(self.accuracy(threshold), self.model_sizes, self.train_seconds, fs=fs)

    def to_dict(self, threshold: float | Sequence[float] | Array | None = None) -> dict[str, Any]:
        """JSON-safe summary: config, task names, error tensors (NaN -> null), logs, sizes, accuracy, CL summary."""
        thr = self._thresholds(threshold) if self.task_names else np.zeros(0)
        out: dict[str, Any] = {
            "config": config_to_dict(self.config),
            "dataset": self.dataset,
            "task_names": self.task_names,
            "seed": self.seed,
            "method": self.method,
            "eval_points": self.eval_points,
            "spreads": self.spreads,
            "stopped": self.stopped,
            "dtw_errors": self.dtw_errors,
            "quaternion_errors": self.quaternion_errors,
            "train_seconds": self.train_seconds,
            "iterations": [log.iterations for log in self.logs],
            "loss_curves": [[asdict(p) for p in log.curve] for log in self.logs],
            "num_params": self.num_params,
            "model_sizes": self.model_sizes,
            "threshold": thr,
            "accuracy": self.accuracy(thr) if self.task_names else [],
            "summary": self.summary(thr) if len(self.task_names) >= 2 else None,
        }
        return _json_safe(out)

    def to_json(self, threshold: float | Sequence[float] | Array | None = None, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(threshold), indent=indent, allow_nan=False)

    def save(self, path: str | Path) -> Path:
        """:func:`save` of this run's hypernetwork, config and tasks."""
        from modec.clfd.checkpoint import save  # the checkpoint reads back through this module's training

        return save(path, self.hnet, self.config, self.tasks, method=self.method)
