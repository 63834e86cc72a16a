"""Metrics of continual learning from demonstration (seed 001, thesis section 4.2 and Appendix B).

The seed ("Exploring Hypernetworks for Continual Learning from Demonstration") reports, "mostly in
line with Auddy et al. (2023a)", but without formulas:

* the *DTW error* of predicted against demonstrated positions (Jekel et al. 2019, Urain et al. 2020),
* the *quaternion error* of predicted against demonstrated orientations (Ude et al. 2014,
  Saveriano et al. 2019),
* the continual-learning criteria ACC, REM, MS and SSS of Díaz-Rodríguez et al. (2018), the
  criteria TE and FS of Auddy et al. (2023a), and their aggregates CL_sco and CL_stab
  (the column set of every table in its Appendix B: ACC REM MS TE FS SSS CL_sco CL_stab).

The formulas below follow the original papers and the public code of Auddy et al. (2023a)
(github.com/sayantanauddy/clfd, ``imitation_cl/metrics`` and ``imitation_cl/plot``), which the seed's
own repository copies. Two checks against the seed's Table B.1 (NODE, Adam): CL_sco is the plain mean
of the six criteria and CL_stab is one minus their *sample* standard deviation (ddof=1), both to the
sixth decimal; the ACC entries are multiples of 1/2025 = 1/(45 task pairs x 9 demonstrations x 5 seeds),
i.e. threshold-based accuracies as in Auddy et al. (2023a), not raw errors.

Conventions. A *performance matrix* ``R`` has shape (N, N): ``R[i, j]`` is the performance on task
``j`` after training on tasks ``0..i``. Only the lower triangle including the diagonal (``i >= j``) is
read; the upper triangle may hold anything (NaN included). Errors (DTW, quaternion; lower is better)
become an accuracy-like matrix (higher is better, in [0, 1]) through :func:`accuracy_matrix`, the
fraction of demonstrations whose error is at most a threshold (Auddy et al. 2023a). The threshold is
dataset-specific and not given by the seed, so every caller passes it.

References:
    Auddy, Hollenstein, Saveriano, Rodríguez-Sánchez, Piater (2023a). Continual learning from
        demonstration of robotics skills. Robotics and Autonomous Systems 165, 104427. arXiv:2202.06843.
    Díaz-Rodríguez, Lomonaco, Filliat, Maltoni (2018). Don't forget, there is more than forgetting:
        new metrics for Continual Learning. arXiv:1810.13166.
    Jekel, Venter, Venter, Stander, Haftka (2019). Similarity measures for identifying material
        parameters from hysteresis loops using inverse analysis. Int. J. Material Forming 12, 355-378
        (the ``similaritymeasures`` package whose ``dtw`` Auddy et al. use).
    Ude, Nemec, Petrić, Morimoto (2014). Orientation in Cartesian space dynamic movement primitives.
        ICRA 2014, 2997-3004.
    Saveriano, Franzel, Lee (2019). Merging position and orientation motion primitives. ICRA 2019.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "accuracy_matrix",
    "backward_transfer",
    "backward_transfer_plus",
    "cl_accuracy",
    "cl_score",
    "cl_stability",
    "cl_summary",
    "dtw_error",
    "final_model_size",
    "model_size_efficiency",
    "quaternion_distance",
    "quaternion_error",
    "remembering",
    "samples_storage_size_efficiency",
    "threshold_accuracy",
    "time_efficiency",
]

UNIT_TOLERANCE = 1e-3
"""Default largest accepted | ||q|| - 1 | of a quaternion; quaternions within it are renormalised."""


# --------------------------------------------------------------------------- trajectory errors


def _trajectory(traj: ArrayLike, name: str) -> NDArray[np.float64]:
    """``traj`` as a finite float array of shape (T, D) with T >= 1 and D >= 1, else ValueError."""
    arr = np.asarray(traj, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (T, D), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name} is an empty trajectory (no time steps)")
    if arr.shape[1] == 0:
        raise ValueError(f"{name} has points of dimension 0")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds non-finite values")
    return arr


def dtw_error(predicted: ArrayLike, demonstrated: ArrayLike) -> float:
    """Dynamic time warping distance between two trajectories, Euclidean point cost, path cost summed.

    With ``c(i, j) = ||predicted[i] - demonstrated[j]||_2`` the cumulative cost is

        D(0, 0) = c(0, 0),
        D(i, j) = c(i, j) + min(D(i-1, j), D(i, j-1), D(i-1, j-1)),

    and the error is ``D(n-1, m-1)``: the sum of the point distances along the optimal warping path
    (steps (1, 0), (0, 1), (1, 1), both ends anchored), *not* divided by the path length or the
    number of steps. This is the value ``similaritymeasures.dtw`` returns (Jekel et al. 2019) and the
    one Auddy et al. (2023a) report and recompute in ``imitation_cl/metrics/traj_metrics.py``; the
    seed calls it the DTW error (section 4.2). It is symmetric in its arguments and grows with the
    trajectory length. Cost O(n m) time and memory, the recursion evaluated one anti-diagonal at a time.

    Args:
        predicted: shape (n, D), the predicted positions in time order.
        demonstrated: shape (m, D), the demonstrated positions; n and m may differ.
    """
    a = _trajectory(predicted, "predicted")
    b = _trajectory(demonstrated, "demonstrated")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"point dimensions differ: predicted has {a.shape[1]}, demonstrated {b.shape[1]}")
    n, m = a.shape[0], b.shape[0]
    squared = np.zeros((n, m))
    for k in range(a.shape[1]):  # one (n, m) temporary per coordinate instead of an (n, m, D) one
        squared += np.subtract.outer(a[:, k], b[:, k]) ** 2
    # Padded layout: cell (i, j) of the 1-based recursion sits at flat index i * (m + 1) + j, so the
    # anti-diagonal i + j = s is a slice of stride m and its three predecessors are the same slice
    # shifted by m + 1 (up), 1 (left) and m + 2 (diagonal).
    cost = np.zeros((n + 1, m + 1))
    cost[1:, 1:] = np.sqrt(squared)
    acc = np.full((n + 1, m + 1), np.inf)
    acc[0, 0] = 0.0
    cost_flat = cost.ravel()
    acc_flat = acc.ravel()
    for s in range(2, n + m + 1):
        i_lo, i_hi = max(1, s - m), min(n, s - 1)
        lo, hi = i_lo * m + s, i_hi * m + s + 1
        best = np.minimum(acc_flat[lo - m - 1 : hi - m - 1 : m], acc_flat[lo - 1 : hi - 1 : m])
        np.minimum(best, acc_flat[lo - m - 2 : hi - m - 2 : m], out=best)
        acc_flat[lo:hi:m] = cost_flat[lo:hi:m] + best
    return float(acc[n, m])


def _unit_quaternions(q: ArrayLike, name: str, unit_tol: float) -> NDArray[np.float64]:
    """``q`` as finite quaternions of shape (..., 4) renormalised to unit length, else ValueError."""
    arr = np.asarray(q, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (..., 4), got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name} holds no quaternions")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} holds non-finite values")
    norms = np.linalg.norm(arr, axis=-1, keepdims=True)
    worst = float(np.max(np.abs(norms - 1.0)))
    if worst > unit_tol:
        raise ValueError(f"{name} is not a unit quaternion: | ||q|| - 1 | reaches {worst:.3g} > {unit_tol:g}")
    return arr / norms


def _quaternion_product_conjugate(q1: NDArray[np.float64], q2: NDArray[np.float64]) -> NDArray[np.float64]:
    """``q1 * conj(q2)`` (Hamilton product) of scalar-first quaternions (w, x, y, z), along the last axis."""
    w1, v1 = q1[..., :1], q1[..., 1:]
    w2, v2 = q2[..., :1], -q2[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    v = w1 * v2 + w2 * v1 + np.cross(v1, v2)
    return np.concatenate([w, v], axis=-1)


def quaternion_distance(q1: ArrayLike, q2: ArrayLike, unit_tol: float = UNIT_TOLERANCE) -> NDArray[np.float64]:
    """Rotation distance of each pair of unit quaternions, d = 2 ||log(q1 * conj(q2))|| on the short way.

    With ``r = q1 * conj(q2) = (w, v)`` (scalar first) the quaternion logarithm is
    ``log r = atan2(||v||, w) v / ||v||`` (0 when v = 0), so ``2 ||log r||`` (Ude et al. 2014,
    Saveriano et al. 2019) is the angle of the relative rotation. q and -q are the same rotation, so
    ``r`` is first replaced by ``-r`` when ``w < 0``:

        d(q1, q2) = 2 atan2(||v||, |w|)  in [0, pi],

    which equals ``2 arccos(|<q1, q2>|)`` (``w`` is the 4-vector dot product); atan2 keeps small
    angles accurate. d(q, q) = d(q, -q) = 0 and d(identity, rotation by a about any axis) = a for a
    in [0, pi], 2 pi - a for a in [pi, 2 pi]. The value does not depend on whether the components are
    stored scalar-first or scalar-last (it is a function of the dot product alone). Auddy et al.
    (2023a, ``imitation_cl/metrics/ori_metrics.py``) compute ``arccos(w)`` without the factor 2 and
    without the sign choice; their numbers are half of these whenever ``w >= 0``.

    Args:
        q1: shape (..., 4), unit quaternions (w, x, y, z).
        q2: the same shape as ``q1``.
        unit_tol: largest accepted | ||q|| - 1 |; accepted quaternions are renormalised.
    """
    a = _unit_quaternions(q1, "q1", unit_tol)
    b = _unit_quaternions(q2, "q2", unit_tol)
    if a.shape != b.shape:
        raise ValueError(f"quaternion arrays differ in shape: q1 {a.shape}, q2 {b.shape}")
    r = _quaternion_product_conjugate(a, b)
    return 2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))


def quaternion_error(predicted: ArrayLike, demonstrated: ArrayLike, unit_tol: float = UNIT_TOLERANCE) -> float:
    """Quaternion error of an orientation trajectory: the mean over time of :func:`quaternion_distance`.

    ``(1 / T) * sum_t 2 ||log(predicted[t] * conj(demonstrated[t]))||`` with the sign of each product
    chosen so the angle is at most pi, in radians. Time-aligned (no warping), as in Auddy et al.
    (2023a), who average the per-step distance over the trajectory.

    Args:
        predicted: shape (T, 4), unit quaternions (w, x, y, z) in time order.
        demonstrated: shape (T, 4), the demonstrated orientations at the same time steps.
        unit_tol: largest accepted | ||q|| - 1 |; accepted quaternions are renormalised.
    """
    for name, traj in (("predicted", predicted), ("demonstrated", demonstrated)):
        shape = np.shape(traj)
        if len(shape) != 2 or shape[1] != 4:
            raise ValueError(f"{name} must have shape (T, 4), got shape {shape}")
        if shape[0] == 0:
            raise ValueError(f"{name} is an empty trajectory (no time steps)")
    return float(np.mean(quaternion_distance(predicted, demonstrated, unit_tol)))


# --------------------------------------------------------------------------- errors to accuracies


def threshold_accuracy(errors: ArrayLike, threshold: float) -> float:
    """Fraction of errors at most ``threshold``: ``|{k : e_k <= threshold}| / K`` (Auddy et al. 2023a).

    A predicted trajectory counts as accurate when its error (e.g. its DTW error against the
    demonstration) does not exceed a dataset-specific threshold, as in ``accuracy`` of
    ``imitation_cl/metrics/cl_metrics.py``.

    Args:
        errors: shape (K,), K >= 1 non-negative errors, e.g. one per demonstration of a task.
        threshold: the largest error still counted as accurate.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim != 1 or e.shape[0] == 0:
        raise ValueError(f"errors must have shape (K,) with K >= 1, got shape {e.shape}")
    return float(accuracy_matrix(e.reshape(1, 1, -1), threshold)[0, 0])


def accuracy_matrix(errors: ArrayLike, threshold: ArrayLike) -> NDArray[np.float64]:
    """Accuracy matrix ``R[i, j] = |{k : E[i, j, k] <= threshold_j}| / K`` from an error matrix (Auddy et al. 2023a).

    This is how Auddy et al. (2023a) turn trajectory errors (lower is better) into the accuracies
    (higher is better, in [0, 1]) the Díaz-Rodríguez et al. (2018) criteria expect. Entries above the
    diagonal are not evaluated and come back as NaN.

    Args:
        errors: shape (N, N, K) with ``E[i, j, k]`` the error on demonstration k of task j after training
            on tasks 0..i, or shape (N, N) (one error per entry, K = 1). Only ``i >= j`` is read and must
            be finite and non-negative.
        threshold: finite, non-negative; the largest error still counted as accurate, one for every task or
            shape (N,), one per evaluated task j.
    """
    e = np.asarray(errors, dtype=np.float64)
    if e.ndim == 2:
        e = e[:, :, None]
    if e.ndim != 3:
        raise ValueError(f"errors must have shape (N, N) or (N, N, K), got shape {e.shape}")
    n = e.shape[0]
    if n == 0 or e.shape[1] != n:
        raise ValueError(f"errors must be square in its first two axes with N >= 1, got shape {e.shape}")
    if e.shape[2] == 0:
        raise ValueError("errors has no demonstrations (K = 0)")
    thr = np.asarray(threshold, dtype=np.float64)
    if thr.ndim > 1 or (thr.ndim == 1 and thr.shape[0] != n):
        raise ValueError(f"threshold must be one value or one per task, shape ({n},), got shape {thr.shape}")
    if not np.all(np.isfinite(thr)) or np.any(thr < 0):
        raise ValueError(f"threshold must be finite and non-negative, got {threshold!s}")
    thr = np.broadcast_to(thr, (n,))
    rows, cols = np.tril_indices(n)
    lower = e[rows, cols, :]
    if not np.all(np.isfinite(lower)):
        raise ValueError("errors holds non-finite values on or below the diagonal")
    if np.any(lower < 0):
        raise ValueError("errors holds negative values on or below the diagonal")
    out = np.full((n, n), np.nan)
    out[rows, cols] = np.mean(lower <= thr[cols, None], axis=1)
    return out


# --------------------------------------------------------------------------- Díaz-Rodríguez et al. criteria


def _performance_matrix(matrix: ArrayLike, min_tasks: int = 1) -> NDArray[np.float64]:
    """``matrix`` as a float (N, N) array, N >= ``min_tasks``, finite on and below the diagonal."""
    r = np.asarray(matrix, dtype=np.float64)
    if r.ndim != 2:
        raise ValueError(f"performance matrix must be 2-D (N, N), got shape {r.shape}")
    if r.shape[0] != r.shape[1]:
        raise ValueError(f"performance matrix must be square, got shape {r.shape}")
    if r.shape[0] < min_tasks:
        raise ValueError(f"performance matrix needs at least {min_tasks} task(s), got N = {r.shape[0]}")
    if not np.all(np.isfinite(r[np.tril_indices(r.shape[0])])):
        raise ValueError("performance matrix holds non-finite values on or below the diagonal")
    return r


def cl_accuracy(matrix: ArrayLike) -> float:
    """ACC, the accuracy criterion of Díaz-Rodríguez et al. (2018): ``sum_{i >= j} R[i, j] / (N (N + 1) / 2)``.

    The mean of the lower triangle including the diagonal: every task evaluated after every training
    stage that has seen it. Given an accuracy matrix from :func:`accuracy_matrix` this is the ACC of
    Auddy et al. (2023a) and of the seed (Appendix B, in [0, 1], higher is better). Given a raw error
    matrix it is the mean error over the same entries (lower is better), a figure not reported by either.

    Args:
        matrix: shape (N, N), ``R[i, j]`` the performance on task j after training on tasks 0..i.
    """
    r = _performance_matrix(matrix)
    return float(np.mean(r[np.tril_indices(r.shape[0])]))


def backward_transfer(matrix: ArrayLike) -> float:
    """BWT of Díaz-Rodríguez et al. (2018): ``sum_{i > j} (R[i, j] - R[j, j]) / (N (N - 1) / 2)``.

    The mean change of performance on a task between the end of its own training and every later
    stage; negative means forgetting when higher ``R`` is better. Needs N >= 2.

    Args:
        matrix: shape (N, N), higher is better (an accuracy matrix).
    """
    r = _performance_matrix(matrix, min_tasks=2)
    rows, cols = np.tril_indices(r.shape[0], k=-1)
    return float(np.mean(r[rows, cols] - r[cols, cols]))


def backward_transfer_plus(matrix: ArrayLike) -> float:
    """BWT+ of Díaz-Rodríguez et al. (2018): ``max(BWT, 0)``, the positive part of backward transfer.

    Args:
        matrix: shape (N, N), higher is better (an accuracy matrix), N >= 2.
    """
    return max(backward_transfer(matrix), 0.0)


def remembering(matrix: ArrayLike) -> float:
    """REM of Díaz-Rodríguez et al. (2018): ``1 - |min(BWT, 0)|``; 1 when nothing is forgotten.

    With accuracies in [0, 1] (Auddy et al. 2023a, the seed) REM is in [0, 1]. For an error
    matrix (lower is better) pass accuracies from :func:`accuracy_matrix`, or the negated errors:
    BWT's sign assumes that higher is better.

    Args:
        matrix: shape (N, N), higher is better (an accuracy matrix), N >= 2.
    """
    return 1.0 - abs(min(backward_transfer(matrix), 0.0))


def _positive_vector(values: ArrayLike, name: str, allow_zero: bool = False) -> NDArray[np.float64]:
    """``values`` as a finite 1-D float array of length >= 1, all > 0 (or >= 0 with ``allow_zero``)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.shape[0] == 0:
        raise ValueError(f"{name} must have shape (N,) with N >= 1, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} holds non-finite values")
    if np.any(v < 0) if allow_zero else np.any(v <= 0):
        raise ValueError(f"{name} must be {'non-negative' if allow_zero else 'positive'}, got {v.tolist()}")
    return v


def model_size_efficiency(model_sizes: ArrayLike) -> float:
    """MS of Díaz-Rodríguez et al. (2018): ``min(1, (1 / N) sum_i Mem(theta_1) / Mem(theta_i))``.

    How little the model grows over the task sequence (1: not at all). Auddy et al. (2023a) count
    ``Mem`` as the number of parameters a method holds after training on each task (for a hypernetwork:
    its weights plus the task embeddings learnt so far, which is why the seed's MS is just below 1).

    Args:
        model_sizes: shape (N,), ``Mem(theta_i)`` after training on task i (parameters or bytes), > 0.
    """
    m = _positive_vector(model_sizes, "model_sizes")
    return float(min(1.0, np.mean(m[0] / m)))


def samples_storage_size_efficiency(stored_samples: ArrayLike, dataset_size: float) -> float:
    """SSS of Díaz-Rodríguez et al. (2018): ``1 - min(1, ((1 / N) sum_i Mem(M_i)) / Mem(D))``.

    ``Mem(M_i)`` is the memory of the samples kept (e.g. for replay) while learning task i and
    ``Mem(D)`` that of the whole training set. Hypernetworks keep no samples, so their SSS is 1, as in
    every table of the seed. Auddy et al. (2023a) score a replay baseline that keeps all data of tasks
    0..i as ``Mem(M_i) = i + 1`` tasks' worth of a ``Mem(D) = N`` tasks' data set.

    Args:
        stored_samples: shape (N,), ``Mem(M_i)`` during task i, >= 0, in the unit of ``dataset_size``.
        dataset_size: ``Mem(D)``, > 0.
    """
    s = _positive_vector(stored_samples, "stored_samples", allow_zero=True)
    if not np.isfinite(dataset_size) or dataset_size <= 0:
        raise ValueError(f"dataset_size must be finite and positive, got {dataset_size}")
    return float(1.0 - min(1.0, np.mean(s) / dataset_size))


def time_efficiency(train_times: ArrayLike) -> float:
    """TE of Auddy et al. (2023a): ``min(1, (1 / N) sum_i t_1 / t_i)``, t_i the time to train on task i.

    The seed names TE "presented by Auddy et al. (2023a)" without a formula; this is the one in their
    code (``compute_time_efficiency`` in ``imitation_cl/plot/cl_plots.py``), shaped like MS: 1 when no
    task takes longer to learn than the first. It stands in for the computational efficiency CE of
    Díaz-Rodríguez et al. (2018), which counts operations instead of time.

    Args:
        train_times: shape (N,), wall-clock training time of each task in order (any unit), > 0.
    """
    t = _positive_vector(train_times, "train_times")
    return float(min(1.0, np.mean(t[0] / t)))


def final_model_size(final_sizes: ArrayLike) -> NDArray[np.float64]:
    """FS of Auddy et al. (2023a): ``FS_k = 1 - Mem_k / max_l Mem_l`` over the compared methods' final models.

    The size of each method's model after the last task relative to the largest among the methods
    compared, so the largest scores 0 (the seed: "The HN plot shows 0 for FS as it has more
    parameters than the CHN"). Formula from ``final_model_size`` in Auddy et al.'s
    ``imitation_cl/plot/cl_plots.py``; the seed gives none.

    Args:
        final_sizes: shape (M,), the final parameter count of each compared method, > 0.
    """
    f = _positive_vector(final_sizes, "final_sizes")
    return 1.0 - f / np.max(f)


def _criteria(criteria: ArrayLike) -> NDArray[np.float64]:
    """``criteria`` as a finite 1-D float array with at least one entry."""
    c = np.asarray(criteria, dtype=np.float64)
    if c.ndim != 1 or c.shape[0] == 0:
        raise ValueError(f"criteria must have shape (C,) with C >= 1, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("criteria holds non-finite values")
    return c


def cl_score(criteria: ArrayLike, weights: ArrayLike | None = None) -> float:
    """CL_score of Díaz-Rodríguez et al. (2018): ``sum_i w_i c_i`` with ``w_i >= 0``, ``sum_i w_i = 1``.

    The default weights are equal (``1 / C``), as in Auddy et al. (2023a) and the seed, whose CL_sco
    is the mean of (ACC, REM, MS, TE, FS, SSS) (checked on Table B.1).

    Args:
        criteria: shape (C,), the criteria, each in [0, 1] with higher better.
        weights: shape (C,), non-negative and summing to 1 (tolerance 1e-9); equal when None.
    """
    c = _criteria(criteria)
    if weights is None:
        return float(np.mean(c))
    w = np.asarray(weights, dtype=np.float64)
    if w.shape != c.shape:
        raise ValueError(f"weights must have the shape of criteria {c.shape}, got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and non-negative")
    if abs(float(np.sum(w)) - 1.0) > 1e-9:
        raise ValueError(f"weights must sum to 1, got {float(np.sum(w))}")
    return float(np.dot(w, c))


def cl_stability(criteria: ArrayLike) -> float:
    """CL_stability: ``1 - std(c_1, ..., c_C)``, the sample standard deviation (ddof = 1) of the criteria.

    Díaz-Rodríguez et al. (2018) define CL_stability as one minus the (weighted) standard deviation
    of the criteria; this is the form of Auddy et al.'s code (``create_cl_table`` in
    ``imitation_cl/plot/plots.py``, a pandas ``std`` across the six criteria of a method), which
    reproduces the seed's CL_stab column (Table B.1: 0.611595 for HN, 0.874271 for CHN). Needs C >= 2.

    Args:
        criteria: shape (C,), C >= 2 criteria, each in [0, 1].
    """
    c = _criteria(criteria)
    if c.shape[0] < 2:
        raise ValueError("cl_stability needs at least 2 criteria (sample standard deviation)")
    return float(1.0 - np.std(c - c[0], ddof=1))  # shifted by c[0]: exactly 0 for equal criteria


def cl_summary(
    accuracies: ArrayLike,
    model_sizes: ArrayLike,
    train_times: ArrayLike,
    fs: float,
    sss: float = 1.0,
) -> dict[str, float]:
    """The seed's Appendix B row for one run: ACC, REM, MS, TE, FS, SSS, CL_sco and CL_stab.

    CL_sco and CL_stab are taken over the six criteria in that order with equal weights. The seed
    reports each criterion averaged over 5 seeds and the aggregates of those averages (as Auddy
    et al.'s ``create_cl_table``); to do the same, average the per-run criteria and call
    :func:`cl_score` and :func:`cl_stability` on the averages.

    Args:
        accuracies: shape (N, N), N >= 2, an accuracy matrix (e.g. from :func:`accuracy_matrix`).
        model_sizes: shape (N,), model size after each task, for MS.
        train_times: shape (N,), training time of each task, for TE.
        fs: this method's entry of :func:`final_model_size` (it needs the other methods' sizes).
        sss: :func:`samples_storage_size_efficiency`; 1 for methods that store no samples.
    """
    for name, value in (("fs", fs), ("sss", sss)):
        if not np.isfinite(value) or not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {value}")
    n = np.shape(accuracies)[0] if np.ndim(accuracies) == 2 else None
    for name, values in (("model_sizes", model_sizes), ("train_times", train_times)):
        if n is not None and np.shape(values) != (n,):
            raise ValueError(f"{name} must have one entry per task, shape ({n},), got shape {np.shape(values)}")
    row = {
        "ACC": cl_accuracy(accuracies),
        "REM": remembering(accuracies),
        "MS": model_size_efficiency(model_sizes),
        "TE": time_efficiency(train_times),
        "FS": float(fs),
        "SSS": float(sss),
    }
    criteria: Sequence[float] = list(row.values())
    row["CL_sco"] = cl_score(criteria)
    row["CL_stab"] = cl_stability(criteria)
    return row
