"""Demonstration data of seed 001 (RoboTasks9, seed 4.1; LASA) and the preprocessing the NODE/sNODE targets need.

The data ships inside the package (``modec/clfd/data``, copied from Auddy et al.'s public repositories, MIT licence
and attribution in ``data/LICENSE-clfd-snode`` and ``data/README.md``) and is read with :mod:`importlib.resources`;
nothing is downloaded at run time.

* :func:`load_robottasks9` -- the nine RoboTasks9 tasks in the order of ``robottasks9/sequence.txt`` (seed 4.1),
  each (9 demonstrations, 1000 steps) of position xyz and a unit quaternion wxyz.
* :func:`load_lasa` -- the 26 LASA handwriting shapes, by full or short name, default all in :func:`lasa_names` order.
* :class:`Task` -- one task's raw demonstrations (original units) after temporal subsampling and demo selection.
* :func:`fit_preprocessing` / :func:`to_states` / :func:`from_states` -- the invertible map between raw
  demonstrations and the goal-relative, scaled states y of eq. 3.9-3.10, and :func:`normalised_time`.

The seed says how the data looks (seed 4.1: "1000 steps", "p in R^3", "q in S^3"; Table A.1: "NODE output dim. 6")
but not how it is fed to the networks. The choices made here, each documented where it is made:

1. Goal-relative states: the final point of each demonstration is its goal and becomes the origin, the
   equilibrium of the sNODE (seed 3.4.2). (In both shipped data sets all demonstrations of a task end at one goal.)
2. Orientation: the 3-d quaternion log map r_t = log(q_goal^{-1} q_t) (half the rotation vector, as pyquaternion's
   ``log_map`` used by Auddy et al.), after making each quaternion trajectory sign-continuous (q and -q are one
   rotation). RoboTasks9's state is [position, r] (6-d, Table A.1's "output dim. 6"); LASA's is the 2-d position.
3. Scale: one positive factor for the positions and one for the orientation block, each the largest absolute
   goal-relative value of the task (all demonstrations, steps and axes), so every state coordinate lies in [-1, 1].
   Isotropic per block: shapes are not distorted, and dividing by a scalar keeps the origin where it is. Fitted per
   task (each task has its own hypernetwork-generated field) and inverted exactly, so errors are reported in the
   data's original units.
4. Time: each demonstration's time normalised to [0, 1] (t - t_0) / (t_end - t_0); since both data sets are sampled
   uniformly, all demonstrations of a task then share one grid, which the sNODE takes as its clock input (seed
   3.4.2). RoboTasks9 stores no time; it is recorded at 60 Hz (Auddy et al.'s ``record_freq``), t = step / 60 s.
5. Temporal subsampling ``stride``: keep steps 0, stride, 2 stride, ... and always the final step (the goal), so
   stride 10 turns 1000 steps into 101 (the small preset's ~100) and the last interval may be shorter.
6. Demonstration subset ``demos``: indices into a task's demonstrations (default all), in the given order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "DATASETS",
    "Preprocessing",
    "Task",
    "data_root",
    "fit_preprocessing",
    "from_states",
    "lasa_names",
    "lasa_short_names",
    "load_lasa",
    "load_robottasks9",
    "load_tasks",
    "normalised_time",
    "quaternion_exp",
    "quaternion_log",
    "quaternion_multiply",
    "robottasks9_names",
    "sign_continuous",
    "subsample_indices",
    "to_states",
]

ROBOTTASKS9 = "robottasks9"
LASA = "lasa"
DATASETS: tuple[str, ...] = (ROBOTTASKS9, LASA)
ROBOTTASKS9_HZ = 60.0  # seed silent; Auddy et al.'s RobotTasks loaders use record_freq=60
UNIT_TOLERANCE = 1e-6  # largest accepted | ||q|| - 1 | of a stored quaternion (the shipped data: < 1e-15)
TIME_GRID_TOLERANCE = 1e-6  # largest accepted difference between the demonstrations' normalised time grids

Array = NDArray[np.float64]


# --------------------------------------------------------------------------- the task container


@dataclass(frozen=True, eq=False)
class Task:
    """One task's raw demonstrations in the data's original units, after subsampling and demo selection.

    Attributes:
        name: the task name (RoboTasks9 file stem, e.g. ``"openbox"``; LASA full name, e.g. ``"Angle"``).
        dataset: ``"robottasks9"`` or ``"lasa"``.
        positions: (demos, T, d) float64, d = 3 (RoboTasks9) or 2 (LASA).
        quaternions: (demos, T, 4) float64 unit quaternions w, x, y, z (RoboTasks9), or None (LASA).
        time: (demos, T) float64 time stamps in seconds (RoboTasks9: step / 60 Hz; LASA: the stored ``t``).
        steps: (T,) int, the indices of the kept steps in the stored 1000-step recordings.
        demos: the indices of the kept demonstrations in the stored file.
        stride: the subsampling stride that produced ``steps``.
    """

    name: str
    dataset: str
    positions: Array
    quaternions: Array | None
    time: Array
    steps: NDArray[np.int64]
    demos: tuple[int, ...]
    stride: int

    @property
    def num_demos(self) -> int:
        return self.positions.shape[0]

    @property
    def num_steps(self) -> int:
        return self.positions.shape[1]

    @property
    def state_dim(self) -> int:
        """Dimension of the network state: position dims plus 3 for an orientation (seed Table A.1: 6)."""
        return self.positions.shape[2] + (3 if self.quaternions is not None else 0)


# --------------------------------------------------------------------------- package data


def data_root() -> Traversable:
    """The shipped data directory ``modec/clfd/data`` through :mod:`importlib.resources` (works from a wheel)."""
    return resources.files("modec.clfd") / "data"


def _root(root: Traversable | Path | str | None) -> Traversable | Path:
    return data_root() if root is None else Path(root) if isinstance(root, str) else root


def _require_file(path: Traversable | Path) -> None:
    if not path.is_file():
        raise ValueError(f"data file {path} is missing")


def _read_text(path: Traversable | Path) -> str:
    _require_file(path)
    return path.read_text(encoding="utf-8")


def _read_npy(path: Traversable | Path) -> Array:
    _require_file(path)
    try:
        with path.open("rb") as f:
            arr = np.load(f, allow_pickle=False)
    except Exception as e:  # numpy raises ValueError, EOFError, OSError, ... for a damaged file
        raise ValueError(f"data file {path} is not a readable .npy array: {e}") from e
    if not isinstance(arr, np.ndarray):
        raise ValueError(f"data file {path} is not a .npy array")
    return np.asarray(arr, dtype=np.float64)


def _read_npz(path: Traversable | Path, keys: Sequence[str]) -> dict[str, Array]:
    _require_file(path)
    try:
        with path.open("rb") as f, np.load(f, allow_pickle=False) as z:
            files = list(z.files)
            arrays = {k: np.asarray(z[k], dtype=np.float64) for k in keys if k in files}
    except Exception as e:  # zipfile.BadZipFile, ValueError, EOFError, ... for a damaged file
        raise ValueError(f"data file {path} is not a readable .npz archive: {e}") from e
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise ValueError(f"data file {path} lacks the arrays {missing} (has {files})")
    return arrays


def robottasks9_names(root: Traversable | Path | str | None = None) -> list[str]:
    """The RoboTasks9 task names in continual-learning order (``robottasks9/sequence.txt``, seed 4.1)."""
    text = _read_text(_root(root) / ROBOTTASKS9 / "sequence.txt")
    names = [line.strip().removesuffix(".npy") for line in text.splitlines() if line.strip()]
    if not names or len(set(names)) != len(names):
        raise ValueError(f"robottasks9/sequence.txt must list distinct task files, got {names}")
    return names


def lasa_short_names(root: Traversable | Path | str | None = None) -> dict[str, str]:
    """LASA full name -> short name, in the order of ``lasa/lasa_names.json``."""
    path = _root(root) / LASA / "lasa_names.json"
    try:
        mapping = json.loads(_read_text(path))
    except json.JSONDecodeError as e:
        raise ValueError(f"data file {path} is not valid JSON: {e}") from e
    if not isinstance(mapping, dict) or not all(isinstance(v, str) for v in mapping.values()):
        raise ValueError(f"data file {path} must map full names to short names")
    return dict(mapping)


def lasa_names(root: Traversable | Path | str | None = None) -> list[str]:
    """The 26 LASA shapes' full names in their documented order, the default task order of :func:`load_lasa`.

    The order of ``lasa_names.json``, which is Auddy et al. 2023a's ``lasa_sequence_all.txt`` (Angle, BendedLine,
    CShape, ..., Zshape). File ``task_xN_yN.npz`` holds the N-th shape of this list (the stored files carry no
    names; the one near-straight shape, path length / chord 1.02, is N = 11, ``Line``).
    """
    return list(lasa_short_names(root))


# --------------------------------------------------------------------------- loading


def subsample_indices(num_steps: int, stride: int) -> NDArray[np.int64]:
    """Steps 0, stride, 2 stride, ... and always the final step ``num_steps - 1`` (the goal).

    stride 1 keeps all steps; stride 10 keeps 101 of 1000 (0, 10, ..., 990, 999); stride 50 keeps 21.
    """
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer):
        raise ValueError(f"stride must be an integer, got {stride!r}")
    if num_steps < 2:
        raise ValueError(f"a demonstration needs at least 2 steps, got {num_steps}")
    if not 1 <= stride <= num_steps - 1:
        raise ValueError(f"stride must be in [1, {num_steps - 1}] for {num_steps} steps, got {stride}")
    idx = np.arange(0, num_steps, int(stride))
    if idx[-1] != num_steps - 1:
        idx = np.append(idx, num_steps - 1)
    return idx.astype(np.int64)


def _demo_indices(demos: Sequence[int] | None, available: int) -> tuple[int, ...]:
    if demos is None:
        return tuple(range(available))
    if isinstance(demos, int | str) or not all(isinstance(d, int | np.integer) for d in demos):
        raise ValueError(f"demos must be a sequence of demonstration indices, got {demos!r}")
    chosen = tuple(int(d) for d in demos)
    if not chosen:
        raise ValueError("demos selects no demonstration")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"demos repeats a demonstration: {chosen}")
    bad = [d for d in chosen if not 0 <= d < available]
    if bad:
        raise ValueError(f"demonstration indices {bad} out of range; the task has {available} demonstrations")
    return chosen


def _check_finite(arr: Array, what: str) -> None:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} holds non-finite values")


def _normalise_quaternions(q: Array, what: str) -> Array:
    norms = np.linalg.norm(q, axis=-1, keepdims=True)
    worst = float(np.max(np.abs(norms - 1.0)))
    if worst > UNIT_TOLERANCE:
        raise ValueError(f"{what} holds non-unit quaternions: | ||q|| - 1 | reaches {worst:.3g}")
    return q / norms


def _select(arr: Array, demos: tuple[int, ...], steps: NDArray[np.int64]) -> Array:
    return np.ascontiguousarray(arr[list(demos)][:, steps])


def load_robottasks9(
    names: Sequence[str] | None = None,
    *,
    stride: int = 1,
    demos: Sequence[int] | None = None,
    root: Traversable | Path | str | None = None,
) -> list[Task]:
    """RoboTasks9 tasks (seed 4.1) in ``sequence.txt`` order, or the given ``names`` in the given order.

    Each file ``robottasks9/<name>.npy`` is float64 (9, 1000, 7): position x, y, z then quaternion w, x, y, z.
    ``stride``: see :func:`subsample_indices`; ``demos``: indices of the demonstrations to keep (default all 9).
    ``root`` replaces the shipped data directory (tests). Unknown names, bad strides/demos and malformed files raise
    ValueError naming the problem.
    """
    base = _root(root)
    order = robottasks9_names(base)
    chosen = order if names is None else [str(n).removesuffix(".npy") for n in _names(names)]
    unknown = [n for n in chosen if n not in order]
    if unknown:
        raise ValueError(f"unknown RoboTasks9 task(s) {unknown}; expected names from {order}")
    tasks = []
    for name in chosen:
        path = base / ROBOTTASKS9 / f"{name}.npy"
        data = _read_npy(path)
        if data.ndim != 3 or data.shape[2] != 7 or data.shape[1] < 2:
            raise ValueError(f"data file {path} must have shape (demos, T >= 2, 7), got {data.shape}")
        _check_finite(data, f"data file {path}")
        steps = subsample_indices(data.shape[1], stride)
        keep = _demo_indices(demos, data.shape[0])
        quats = _normalise_quaternions(_select(data[..., 3:], keep, steps), f"data file {path}")
        time = np.broadcast_to(steps / ROBOTTASKS9_HZ, (len(keep), steps.size)).copy()
        tasks.append(Task(name, ROBOTTASKS9, _select(data[..., :3], keep, steps), quats, time, steps, keep, stride))
    return tasks


def load_lasa(
    names: Sequence[str] | None = None,
    *,
    stride: int = 1,
    demos: Sequence[int] | None = None,
    root: Traversable | Path | str | None = None,
) -> list[Task]:
    """LASA shapes by full (``"Angle"``) or short (``"Ang"``) name; default all 26 in :func:`lasa_names` order.

    Each ``lasa/task_xN_yN.npz`` holds ``pos`` (7, 1000, 2) and ``t`` (7, 1000). Task names are the full names.
    ``stride``, ``demos`` and ``root`` as in :func:`load_robottasks9`.
    """
    base = _root(root)
    mapping = lasa_short_names(base)
    full = list(mapping)
    by_short = {short: name for name, short in mapping.items()}
    chosen = full if names is None else [by_short.get(str(n), str(n)) for n in _names(names)]
    unknown = [n for n in chosen if n not in mapping]
    if unknown:
        raise ValueError(f"unknown LASA shape(s) {unknown}; expected a full or short name from {mapping}")
    tasks = []
    for name in chosen:
        idx = full.index(name)
        path = base / LASA / f"task_x{idx}_y{idx}.npz"
        arrays = _read_npz(path, ("pos", "t"))
        pos, t = arrays["pos"], arrays["t"]
        if pos.ndim != 3 or pos.shape[2] != 2 or pos.shape[1] < 2 or t.shape != pos.shape[:2]:
            raise ValueError(f"data file {path} must hold pos (demos, T >= 2, 2) and t (demos, T), got {pos.shape}")
        _check_finite(pos, f"data file {path}")
        _check_finite(t, f"data file {path}")
        steps = subsample_indices(pos.shape[1], stride)
        keep = _demo_indices(demos, pos.shape[0])
        tasks.append(Task(name, LASA, _select(pos, keep, steps), None, _select(t, keep, steps), steps, keep, stride))
    return tasks


def _names(names: Sequence[str]) -> list[str]:
    if isinstance(names, str):
        raise ValueError(f"names must be a sequence of task names, got the string {names!r}")
    chosen = list(names)
    if not chosen:
        raise ValueError("names selects no task")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"names repeats a task: {chosen}")
    return chosen


def load_tasks(
    dataset: str,
    names: Sequence[str] | None = None,
    *,
    stride: int = 1,
    demos: Sequence[int] | None = None,
    root: Traversable | Path | str | None = None,
) -> list[Task]:
    """:func:`load_robottasks9` or :func:`load_lasa` by dataset name (``"robottasks9"`` or ``"lasa"``)."""
    if dataset == ROBOTTASKS9:
        return load_robottasks9(names, stride=stride, demos=demos, root=root)
    if dataset == LASA:
        return load_lasa(names, stride=stride, demos=demos, root=root)
    raise ValueError(f"unknown dataset {dataset!r}; expected one of {DATASETS}")


# --------------------------------------------------------------------------- quaternions (w, x, y, z)


def quaternion_multiply(a: Array, b: Array) -> Array:
    """Hamilton product a b of scalar-first quaternions, broadcast over leading axes."""
    w1, v1 = a[..., :1], a[..., 1:]
    w2, v2 = b[..., :1], b[..., 1:]
    w = w1 * w2 - np.sum(v1 * v2, axis=-1, keepdims=True)
    return np.concatenate([w, w1 * v2 + w2 * v1 + np.cross(v1, v2)], axis=-1)


def _conjugate(q: Array) -> Array:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_log(q: Array) -> Array:
    """Log map of unit quaternions, (..., 4) -> (..., 3): log(w, v) = atan2(||v||, w) v / ||v|| (0 at v = 0).

    A rotation by angle a about the unit axis u, q = (cos(a/2), sin(a/2) u), maps to (a/2) u: half the rotation
    vector, pyquaternion's ``log_map`` convention (Auddy et al.). atan2 on [0, pi] keeps the branch of w < 0 (q and -q
    differ), so :func:`quaternion_exp` inverts it exactly; make trajectories sign-continuous first.
    """
    v = q[..., 1:]
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = np.arctan2(norm, q[..., :1])
    tiny = norm < 1e-300
    ratio = np.where(tiny, 0.0, angle / np.where(tiny, 1.0, norm))
    return ratio * v


def quaternion_exp(r: Array) -> Array:
    """Exp map, (..., 3) -> unit quaternions (..., 4): exp(r) = (cos ||r||, sin ||r|| r / ||r||).

    Renormalised: for a large ||r|| (a diverging NODE's rollout) cos and sinc lose the digits that make the result
    unit (||q|| - 1 reached 7e-3 at ||r|| ~ 1e8); the rotation is unchanged by the division.
    """
    norm = np.linalg.norm(r, axis=-1, keepdims=True)
    q = np.concatenate([np.cos(norm), np.sinc(norm / np.pi) * r], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def sign_continuous(q: Array) -> Array:
    """Flip quaternions along axis -2 (time) so consecutive ones have a non-negative dot product.

    Anchored at the final quaternion (the goal keeps its stored sign): walking backwards, q_t becomes -q_t when
    <q_t, q_{t+1}> < 0. q and -q are the same rotation, so the trajectory is unchanged as a rotation, but its log
    map relative to the goal becomes continuous. The shipped RoboTasks9 data is already continuous.
    """
    out = np.array(q, dtype=np.float64, copy=True)
    for t in range(out.shape[-2] - 2, -1, -1):
        flip = np.sum(out[..., t, :] * out[..., t + 1, :], axis=-1) < 0
        out[..., t, :][flip] *= -1.0
    return out


# --------------------------------------------------------------------------- preprocessing


@dataclass(frozen=True, eq=False)
class Preprocessing:
    """Parameters of the invertible raw <-> state map of one task (fitted by :func:`fit_preprocessing`).

    Attributes:
        goal_position: (demos, d) each demonstration's final position, the origin of its states.
        goal_quaternion: (demos, 4) each demonstration's final (stored-sign) quaternion, or None (LASA).
        position_scale: the position block's divisor, max |p_t - p_goal| over the task.
        orientation_scale: the orientation block's divisor, max |log(q_goal^{-1} q_t)| over the task, or None.
    """

    goal_position: Array
    goal_quaternion: Array | None
    position_scale: float
    orientation_scale: float | None

    def to_dict(self) -> dict[str, object]:
        """JSON-safe form (floats round-trip exactly through :mod:`json`)."""
        return {
            "goal_position": self.goal_position.tolist(),
            "goal_quaternion": None if self.goal_quaternion is None else self.goal_quaternion.tolist(),
            "position_scale": self.position_scale,
            "orientation_scale": self.orientation_scale,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Preprocessing:
        try:
            gq = d["goal_quaternion"]
            os_ = d["orientation_scale"]
            return cls(
                goal_position=np.asarray(d["goal_position"], dtype=np.float64),
                goal_quaternion=None if gq is None else np.asarray(gq, dtype=np.float64),
                position_scale=float(d["position_scale"]),
                orientation_scale=None if os_ is None else float(os_),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"malformed preprocessing parameters: {e!r}") from e


def _orientation_log(quaternions: Array, goal: Array) -> Array:
    """r_t = log(q_goal^{-1} q_t) of sign-continuous trajectories, (demos, T, 3)."""
    return quaternion_log(quaternion_multiply(_conjugate(goal)[:, None, :], sign_continuous(quaternions)))


def _max_abs(x: Array, what: str) -> float:
    scale = float(np.max(np.abs(x)))
    if not np.isfinite(scale) or scale <= 0.0:
        raise ValueError(f"cannot fit a scale: the {what} never leave the goal (max |value| = {scale})")
    return scale


def fit_preprocessing(task: Task) -> Preprocessing:
    """Goals (each demonstration's final point) and the two per-task scale divisors (module docstring, 1-3)."""
    goal_position = task.positions[:, -1, :].copy()
    position_scale = _max_abs(task.positions - goal_position[:, None, :], f"positions of task {task.name!r}")
    if task.quaternions is None:
        return Preprocessing(goal_position, None, position_scale, None)
    goal_quaternion = task.quaternions[:, -1, :].copy()
    orientation = _orientation_log(task.quaternions, goal_quaternion)
    orientation_scale = _max_abs(orientation, f"orientations of task {task.name!r}")
    return Preprocessing(goal_position, goal_quaternion, position_scale, orientation_scale)


def _check_prep(prep: Preprocessing, demos: int) -> None:
    if prep.goal_position.shape[0] != demos:
        raise ValueError(f"preprocessing was fitted for {prep.goal_position.shape[0]} demonstrations, got {demos}")


def to_states(task: Task, prep: Preprocessing) -> Array:
    """Raw demonstrations -> states y (demos, T, state_dim): [(p - p_goal) / s_p, log(q_goal^{-1} q) / s_r]."""
    _check_prep(prep, task.num_demos)
    position = (task.positions - prep.goal_position[:, None, :]) / prep.position_scale
    if task.quaternions is None:
        return position
    if prep.goal_quaternion is None or prep.orientation_scale is None:
        raise ValueError(f"task {task.name!r} has orientations but the preprocessing has no orientation block")
    orientation = _orientation_log(task.quaternions, prep.goal_quaternion) / prep.orientation_scale
    return np.concatenate([position, orientation], axis=-1)


def from_states(states: Array, prep: Preprocessing) -> tuple[Array, Array | None]:
    """States (demos, T, state_dim) -> (positions (demos, T, d), quaternions (demos, T, 4) or None), original units.

    The inverse of :func:`to_states`: p = p_goal + s_p y_pos, q = q_goal exp(s_r y_ori). Quaternions come back
    sign-continuous with the goal's stored sign (the stored ones, where the data was continuous to begin with).
    """
    states = np.asarray(states, dtype=np.float64)
    _check_prep(prep, states.shape[0])
    d = prep.goal_position.shape[1]
    expected = d + (3 if prep.goal_quaternion is not None else 0)
    if states.ndim != 3 or states.shape[2] != expected:
        raise ValueError(f"states must have shape (demos, T, {expected}), got {states.shape}")
    positions = prep.goal_position[:, None, :] + prep.position_scale * states[..., :d]
    if prep.goal_quaternion is None or prep.orientation_scale is None:
        return positions, None
    rel = quaternion_exp(prep.orientation_scale * states[..., d:])
    return positions, quaternion_multiply(prep.goal_quaternion[:, None, :], rel)


def normalised_time(task: Task) -> Array:
    """The task's common time grid in [0, 1], (T,): (t - t_0) / (t_end - t_0) per demonstration (choice 4).

    Raises ValueError when the demonstrations' normalised grids differ (non-uniform sampling), as one batched
    integration needs one grid.
    """
    t = task.time
    span = t[:, -1] - t[:, 0]
    if np.any(span <= 0) or np.any(np.diff(t, axis=1) <= 0):
        raise ValueError(f"time stamps of task {task.name!r} must increase strictly")
    grid = (t - t[:, :1]) / span[:, None]
    worst = float(np.max(np.abs(grid - grid[:1])))
    if worst > TIME_GRID_TOLERANCE:
        raise ValueError(f"demonstrations of task {task.name!r} have different normalised time grids ({worst:.3g})")
    return grid[0].copy()
