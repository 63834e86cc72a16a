"""Continual training and evaluation of seed 001: one hypernetwork learns a sequence of LfD tasks, one at a time.

For task m (seed 3.1, eq. 3.1-3.2, and 3.4, eq. 3.10):

1. add a task embedding e_m ~ N(0, 1) (:meth:`~modec.clfd.hypernetworks.HypernetBase.add_task`);
2. snapshot H(e_l; Phi*) of the earlier embeddings l < m (the targets of the regulariser, eq. 3.2);
3. create the optimiser (``config.train.optimiser`` at ``config.train.lr``) over Phi and e_m only;
4. train ``config.train.iterations`` full-batch steps on all the task's demonstrations: theta_m = H(e_m; Phi), roll
   out the target from every demonstration's first state over the task's time grid, loss = eq. 3.10
   (:func:`~modec.clfd.node.trajectory_loss`) + :func:`~modec.clfd.hypernetworks.regulariser` (beta);
5. evaluate EVERY task seen so far (l <= m): theta_l = H(e_l; Phi), roll out from each demonstration's start, map
   back to the data's original units (:func:`~modec.clfd.data.from_states`) and compute per demonstration the DTW
   error of the positions and the quaternion error of the orientations (:mod:`modec.clfd.metrics`, seed 4.2).

Errors form tensors E[m, l, k] of shape (tasks, tasks, demos), NaN above the diagonal (task l not yet seen after
task m). :class:`ClfdResult` adds per-task training time (for TE), loss curves, parameter counts (for MS/FS), the
accuracy matrix and the seed's Appendix B criteria (:func:`~modec.clfd.metrics.cl_summary`).

Choices where the seed is silent:

* Full-batch training on whole demonstrations (all demonstrations, every kept time step) instead of Auddy et al.'s
  random 20-step subsequences; the seed's loss eq. 3.10 is written over whole trajectories.
* The plain regulariser of :func:`~modec.clfd.hypernetworks.regulariser` (no look-ahead) and one optimiser over Phi
  and e_m (the embedding receives only the task loss gradient, as the regulariser ignores it).
* Errors are computed on the evaluated grid (the task's kept time steps, after ``stride``); the DTW error sums point
  distances, so it grows with the number of points and is not comparable across strides.
* A rollout that leaves the finite numbers (a diverging NODE) gets the error +inf: never accurate.
* Training time excludes the evaluation; the model size after task m is |Phi| + (m + 1) |e| (Auddy et al. 2023a).
* Accuracy threshold: per task, see :data:`SPREAD_FACTOR`.

Checkpoints (:func:`save` / :func:`load`) are safetensors files holding the hypernetwork's state (Phi and all task
embeddings) with JSON metadata: the config, every task's name, dataset, stride, demonstration indices and fitted
preprocessing, so an evaluation can regenerate every task's trajectory later in original units.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from modec.clfd.config import ClfdConfig, TrainConfig
from modec.clfd.data import Preprocessing, Task, fit_preprocessing, from_states, normalised_time, to_states
from modec.clfd.hypernetworks import HypernetBase, build_networks, make_optimiser
from modec.clfd.metrics import dtw_error, quaternion_error
from modec.clfd.node import ODE_METHODS, VectorField
from modec.clfd.results import ClfdResult, LossPoint, TaskLog, demonstration_spread

__all__ = [
    "PreparedTask",
    "evaluate_task",
    "predict",
    "prepare_task",
    "rollout",
    "train_continual",
    "train_continual_seeds",
    "train_task",
]

Array = NDArray[np.float64]
Progress = Callable[[int, int, str], None]

# --------------------------------------------------------------------------- data on the device


@dataclass(frozen=True, eq=False)
class PreparedTask:
    """A task with its fitted preprocessing, its states y (demos, T, state_dim) and time grid t (T,) as tensors."""

    task: Task
    preprocessing: Preprocessing
    states: Tensor
    time: Tensor

    @property
    def name(self) -> str:
        return self.task.name


def prepare_task(
    task: Task,
    preprocessing: Preprocessing | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device = "cpu",
) -> PreparedTask:
    """Fit (or reuse) the preprocessing of ``task`` and move its states and [0, 1] time grid to ``device``."""
    prep = fit_preprocessing(task) if preprocessing is None else preprocessing
    states = torch.as_tensor(to_states(task, prep), dtype=dtype, device=device)
    grid = torch.as_tensor(normalised_time(task), dtype=dtype, device=device)
    return PreparedTask(task, prep, states, grid)


# --------------------------------------------------------------------------- rollout and evaluation


@torch.no_grad()
def rollout(
    hnet: HypernetBase, target: VectorField, task_id: int, prepared: PreparedTask, method: str = "rk4"
) -> Tensor:
    """States (demos, T, state_dim) of theta_l = H(e_l; Phi) integrated from each demonstration's first state."""
    theta = hnet.generate(task_id)
    return target.trajectory(theta, prepared.states[:, 0], prepared.time, method=method)


def predict(
    hnet: HypernetBase, target: VectorField, task_id: int, prepared: PreparedTask, method: str = "rk4"
) -> tuple[Array, Array | None]:
    """:func:`rollout` mapped back to original units: positions (demos, T, d), quaternions (demos, T, 4) or None."""
    states = rollout(hnet, target, task_id, prepared, method).to(torch.float64).cpu().numpy()
    return from_states(states, prepared.preprocessing)


def _error(metric: Callable[[Array, Array], float], predicted: Array, demonstrated: Array) -> float:
    """``metric`` of one demonstration, +inf for a rollout that left the finite numbers (never accurate)."""
    if not np.all(np.isfinite(predicted)):
        return math.inf
    return metric(predicted, demonstrated)


def evaluate_task(
    hnet: HypernetBase, target: VectorField, task_id: int, prepared: PreparedTask, method: str = "rk4"
) -> tuple[Array, Array | None]:
    """Per-demonstration DTW errors of positions and quaternion errors of orientations (None without), seed 4.2."""
    positions, quaternions = predict(hnet, target, task_id, prepared, method)
    task = prepared.task
    dtw = np.array([_error(dtw_error, positions[k], task.positions[k]) for k in range(task.num_demos)])
    if quaternions is None or task.quaternions is None:
        return dtw, None
    quat = np.array([_error(quaternion_error, quaternions[k], task.quaternions[k]) for k in range(task.num_demos)])
    return dtw, quat


# --------------------------------------------------------------------------- training


def _log_every(iterations: int, log_points: int) -> int:
    return max(1, math.ceil(iterations / log_points))


def _stacked(hnets: Sequence[HypernetBase]) -> dict[str, Tensor]:
    """Every parameter of the ensemble's hypernetworks stacked along a new first axis (detached copies)."""
    per_member = [dict(h.named_parameters()) for h in hnets]
    return {name: torch.stack([p[name].detach() for p in per_member]) for name in per_member[0]}


def _unstack(hnets: Sequence[HypernetBase], stacked: dict[str, Tensor]) -> None:
    """Write row s of every stacked tensor back into member s's parameters."""
    with torch.no_grad():
        for s, h in enumerate(hnets):
            for name, p in h.named_parameters():
                p.copy_(stacked[name][s])


def generate(template: HypernetBase, params: dict[str, Tensor], emb: Tensor) -> Tensor:
    """H(e; Phi) of an ensemble: ``params`` stacked (:func:`_stacked`), ``emb`` (S, E) or (S, M, E) -> (S, [M,] P)."""
    return torch.func.functional_call(template, params, (emb,))


def train_task(
    hnets: Sequence[HypernetBase],
    target: VectorField,
    prepared: PreparedTask,
    train: TrainConfig,
    *,
    emb_std: float = 1.0,
    generators: Sequence[torch.Generator | None] | None = None,
    method: str = "rk4",
    log_points: int = 10,
    on_step: Callable[[int, float | None], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> list[TaskLog]:
    """Learn one new task (steps 1-4 of the module docstring) with every member of an ensemble; a TaskLog each.

    The members (one hypernetwork per seed, same config) train together: their parameters are stacked along a
    first axis and one forward/backward pass serves all, which costs little more than one member because these
    small networks are bound by per-operation overhead, not arithmetic. The summed loss gives member s exactly the
    gradient of its own loss, and Adam, RMSProp and SGD act element by element, so each member follows the same
    path it would alone (up to floating-point summation order). Each member's logged seconds are the shared
    wall-clock time divided by the number of members.

    The loss is logged at iteration 0, every ``ceil(iterations / log_points)`` iterations and at the last one run.
    ``on_step(done, loss)`` is called after every iteration (``loss``, the members' mean, only at logged ones, to
    spare syncs); ``should_stop()`` is asked before every iteration and ends the task early.
    """
    if not hnets:
        raise ValueError("train_task needs at least one hypernetwork")
    gens = list(generators) if generators is not None else [None] * len(hnets)
    if len(gens) != len(hnets):
        raise ValueError(f"{len(hnets)} hypernetworks but {len(gens)} generators")
    task_ids = {h.add_task(std=emb_std, generator=g) for h, g in zip(hnets, gens, strict=True)}
    if len(task_ids) != 1:
        raise ValueError(f"the ensemble's members hold different numbers of tasks: {sorted(task_ids)}")
    (task_id,) = task_ids
    template = hnets[0]
    params = _stacked(hnets)
    emb_names = [f"task_embeddings.{j}" for j in range(task_id + 1)]
    phi_names = [n for n in params if not n.startswith("task_embeddings.")]
    for name in [*phi_names, emb_names[-1]]:
        params[name].requires_grad_(True)
    earlier = torch.stack([params[n] for n in emb_names[:-1]], dim=1) if task_id else None  # (S, m, E), fixed
    with torch.no_grad():
        targets = generate(template, params, earlier) if earlier is not None else None  # H(e_l; Phi*), (S, m, P)
    optimiser = make_optimiser(train.optimiser, [params[n] for n in [*phi_names, emb_names[-1]]], train.lr)
    members = len(hnets)
    y, t = prepared.states, prepared.time
    y0 = y[:, 0].expand(members, *y[:, 0].shape)
    every = _log_every(train.iterations, log_points)
    curves: list[list[LossPoint]] = [[] for _ in hnets]
    done = 0
    start = time.perf_counter()
    traj = reg = loss = torch.zeros(members)

    def log(iteration: int) -> None:
        values = (loss.detach().tolist(), traj.detach().tolist(), reg.detach().tolist())
        for s, (lv, tv, rv) in enumerate(zip(*values, strict=True)):
            curves[s].append(LossPoint(iteration, lv, tv, rv))

    for it in range(train.iterations):
        if should_stop is not None and should_stop():
            break
        theta = generate(template, params, params[emb_names[-1]])  # (S, P)
        y_hat = target.trajectory(theta, y0, t, method=method)  # (S, demos, T, d)
        traj = 0.5 * (y_hat - y).pow(2).sum(dim=(-2, -1)).mean(-1)  # eq. 3.10 per member
        if earlier is not None and targets is not None and train.beta:  # targets: set whenever earlier is
            drift = (generate(template, params, earlier) - targets).pow(2).sum(-1)  # (S, m)
            reg = train.beta * drift.sum(-1) / task_id  # eq. 3.2 per member
        else:
            reg = traj.new_zeros(members)
        loss = traj + reg
        optimiser.zero_grad(set_to_none=True)
        loss.sum().backward()
        optimiser.step()
        done = it + 1
        logged = it % every == 0 or done == train.iterations
        if logged:
            log(it)
        if on_step is not None:
            on_step(done, float(loss.detach().mean()) if logged else None)
    if done and (not curves[0] or curves[0][-1].iteration != done - 1):  # stopped early: log the last step run
        log(done - 1)
    seconds = (time.perf_counter() - start) / members
    _unstack(hnets, params)
    return [TaskLog(prepared.name, done, seconds, curve) for curve in curves]


def _check_tasks(tasks: Sequence[Task], config: ClfdConfig, method: str, log_points: int) -> None:
    if not tasks:
        raise ValueError("no tasks to train on")
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be distinct, got {names}")
    datasets = {t.dataset for t in tasks}
    if len(datasets) != 1:
        raise ValueError(f"all tasks must come from one dataset, got {sorted(datasets)}")
    demos = {t.num_demos for t in tasks}
    if len(demos) != 1:
        raise ValueError(f"all tasks need the same number of demonstrations (one error tensor), got {sorted(demos)}")
    for t in tasks:
        if t.state_dim != config.target.state_dim:
            raise ValueError(
                f"task {t.name!r} has {t.state_dim}-d states but the target network's state_dim is "
                f"{config.target.state_dim}"
            )
    if config.train.iterations < 1:
        raise ValueError(f"iterations must be at least 1, got {config.train.iterations}")
    if method not in ODE_METHODS:
        raise ValueError(f"unknown ODE method {method!r}; expected one of {ODE_METHODS}")
    if log_points < 1:
        raise ValueError(f"log_points must be at least 1, got {log_points}")


def _error_tensor(rows: list[list[Array]], demos: int) -> Array:
    """Rows of per-task error vectors (row m holds tasks 0..m) -> (n, n, demos), NaN above the diagonal."""
    n = len(rows)
    out = np.full((n, n, demos), np.nan)
    for m, row in enumerate(rows):
        for j, errors in enumerate(row):
            out[m, j] = errors
    return out


def train_continual(
    tasks: Sequence[Task],
    config: ClfdConfig,
    *,
    seed: int = 0,
    method: str = "rk4",
    log_points: int = 10,
    progress: Progress | None = None,
    stop: Callable[[], bool] | None = None,
    max_seconds: float | None = None,
    device: str | torch.device = "cpu",
) -> ClfdResult:
    """Train one hypernetwork on ``tasks`` in order and evaluate every seen task after each (module docstring).

    Args:
        tasks: from :func:`~modec.clfd.data.load_tasks`, one dataset, equal demonstration counts, states of
            ``config.target.state_dim`` dimensions.
        config: networks and :class:`~modec.clfd.config.TrainConfig` (iterations per task, lr, beta, optimiser).
        seed: seeds the network initialisation and the task embeddings.
        method: ODE solver of :func:`~modec.clfd.node.odeint` (``"rk4"`` or ``"euler"``).
        log_points: about how many losses to log per task.
        progress: ``progress(step, total, note)`` after every iteration (step counts iterations over all tasks,
            total = tasks x iterations) and after every evaluation.
        stop: asked before every iteration; True ends training (the current task is cut short, evaluated, and no
            further task starts). ``max_seconds`` does the same after that many wall-clock seconds.
        device: where the networks and data live.
    """
    (result,) = train_continual_seeds(
        tasks,
        config,
        seeds=[seed],
        method=method,
        log_points=log_points,
        progress=progress,
        stop=stop,
        max_seconds=max_seconds,
        device=device,
    )
    return result


def train_continual_seeds(
    tasks: Sequence[Task],
    config: ClfdConfig,
    *,
    seeds: Sequence[int],
    method: str = "rk4",
    log_points: int = 10,
    progress: Progress | None = None,
    stop: Callable[[], bool] | None = None,
    max_seconds: float | None = None,
    device: str | torch.device = "cpu",
) -> list[ClfdResult]:
    """:func:`train_continual` for several seeds at once, trained as one ensemble (:func:`train_task`).

    Member s is initialised and given task embeddings exactly as ``train_continual(seed=seeds[s])`` would, and
    follows the same training path; the result of each seed is its own :class:`ClfdResult`.
    """
    _check_tasks(tasks, config, method, log_points)
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
    members: list[tuple[HypernetBase, VectorField]] = []
    for seed in seeds:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            members.append(build_networks(config))
    hnets = [h.to(device) for h, _ in members]
    target = members[0][1]
    generators = [torch.Generator().manual_seed(seed) for seed in seeds]
    prepared = [prepare_task(t, device=device) for t in tasks]
    spreads = [demonstration_spread(t) for t in tasks]
    iterations = config.train.iterations
    total = len(tasks) * iterations
    started = time.perf_counter()

    def should_stop() -> bool:
        if stop is not None and stop():
            return True
        return max_seconds is not None and time.perf_counter() - started >= max_seconds

    logs: list[list[TaskLog]] = []  # per task, per member
    dtw_rows: list[list[list[Array]]] = [[] for _ in seeds]
    quat_rows: list[list[list[Array]]] = [[] for _ in seeds]
    for m, task in enumerate(prepared):
        if should_stop():
            break
        offset = m * iterations

        def on_step(done: int, loss: float | None, m: int = m, name: str = task.name, offset: int = offset) -> None:
            if progress is not None:
                note = f"task {m + 1}/{len(tasks)} {name}: iteration {done}/{iterations}"
                progress(offset + done, total, note if loss is None else f"{note}, loss {loss:.4g}")

        task_logs = train_task(
            hnets,
            target,
            task,
            config.train,
            emb_std=config.hypernet.task_emb_std,
            generators=generators,
            method=method,
            log_points=log_points,
            on_step=on_step,
            should_stop=should_stop,
        )
        logs.append(task_logs)
        for s, hnet in enumerate(hnets):
            evaluations = [evaluate_task(hnet, target, j, prepared[j], method) for j in range(m + 1)]
            dtw_rows[s].append([e[0] for e in evaluations])
            quat_rows[s].append([e[1] for e in evaluations if e[1] is not None])
        if progress is not None:
            progress(
                offset + task_logs[0].iterations, total, f"task {m + 1}/{len(tasks)} {task.name}: evaluated 1-{m + 1}"
            )
        if task_logs[0].iterations < iterations:
            break
    demos = tasks[0].num_demos
    has_orientation = tasks[0].quaternions is not None
    emb = config.hypernet.task_emb_dim
    stopped = len(logs) < len(tasks) or (bool(logs) and logs[-1][0].iterations < iterations)
    results = []
    for s, (seed, hnet) in enumerate(zip(seeds, hnets, strict=True)):
        member_logs = [task_logs[s] for task_logs in logs]
        results.append(
            ClfdResult(
                config=config,
                task_names=[log.name for log in member_logs],
                dataset=tasks[0].dataset,
                dtw_errors=_error_tensor(dtw_rows[s], demos),
                quaternion_errors=_error_tensor(quat_rows[s], demos) if has_orientation else None,
                logs=member_logs,
                num_params={"phi": hnet.num_phi(), "task_embedding": emb, "target": target.num_params},
                model_sizes=[hnet.num_phi() + (m + 1) * emb for m in range(len(member_logs))],
                eval_points=tasks[0].num_steps,
                spreads=spreads[: len(member_logs)],
                stopped=stopped,
                seed=seed,
                method=method,
                hnet=hnet,
                target=target,
                tasks=prepared[: len(member_logs)],
            )
        )
    return results
