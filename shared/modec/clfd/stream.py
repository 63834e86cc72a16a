"""The continual-learning-from-demonstration stream's parts that need no process (seed 001; issue 11, point 5).

* :class:`DemoInbox` -- demonstrations as they arrive over the wire, grouped by task, bad and duplicate ones
  counted and dropped;
* :class:`ContinualGenerator` -- one hypernetwork learning each new task as it completes
  (:func:`modec.clfd.training.train_task`), evaluating every task learned so far, and its wire message;
* :func:`load_generator` / :class:`Generator` -- a received generator message turned back into fields;
* :func:`field_units` and :class:`GeneratorPolicy` -- the learned field as an acting policy whose decisions the
  device charges by layer shapes.

The services that run them are in :mod:`services.clfd`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import safetensors.torch
import torch
from torch import Tensor, nn

from modec.clfd.checkpoint import save
from modec.clfd.config import ClfdConfig, config_from_dict, config_to_dict
from modec.clfd.data import Preprocessing
from modec.clfd.demos import (
    GOAL,
    HAND,
    DemoConfig,
    DemoRecord,
    equilibrium_offset,
    from_message,
    to_task,
)
from modec.clfd.hypernetworks import build_networks
from modec.clfd.node import StableNodeField, VectorField, odeint
from modec.clfd.results import demonstration_spread
from modec.clfd.training import PreparedTask, evaluate_task, prepare_task, train_task
from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, linear
from modec.emulation.devices import ExecutionTrace
from modec.envs import STATE_DIM, resolve_tasks
from modec.files import atomic_write
from modec.policies.base import PolicyOutput
from modec.wire.codec import decode_or_none
from modec.wire.keys import actor_id_of
from modec.wire.models import Demonstration, GeneratorTask, GeneratorWeights

log = logging.getLogger("modec.clfd")

ACTION_SCALE_M = 0.01  # Meta-World's action_scale: the mocap moves 1 cm per unit action and step
EVALUATIONS = {"euler": 1, "rk4": 4}  # field evaluations per ODE step
FIELD_UNIT, OVERHEAD_UNIT = "field", "overhead"


# ====================================================================== the learner's parts


class DemoInbox:
    """Demonstrations grouped by task until a task has ``per_task``; tasks become ready in completion order.

    Dropped and counted: a payload that does not decode (``rejected``), one whose actor id is not its key's, whose
    task is not a Meta-World task or whose grid differs from the task's first demonstration (``rejected``), one
    seen before (same actor, incarnation and seq: ``duplicates``), and one of a task already taken (``late``).
    """

    def __init__(self, per_task: int) -> None:
        self.per_task = per_task
        self.pending: dict[str, list[DemoRecord]] = {}
        self.ready: list[str] = []
        self.taken: set[str] = set()
        self._seen: set[tuple[str, str, int]] = set()
        self.received = self.rejected = self.duplicates = self.late = 0

    def offer(self, payload: bytes, key: str) -> bool:
        """Take one payload from ``key``; True if it was kept."""
        message = decode_or_none(payload, Demonstration, key)
        problem = None if message is not None else "undecodable"
        if message is not None and message.actor_id != actor_id_of(key):
            problem = f"actor {message.actor_id!r} on the key of {actor_id_of(key)!r}"
        elif message is not None and message.task not in resolve_tasks("mt50"):
            problem = f"unknown task {message.task!r}"
        if problem is not None:
            self.rejected += 1
            if message is not None:
                log.warning("dropped a demonstration on %s: %s", key, problem)
            return False
        assert message is not None
        ident = (message.actor_id, message.incarnation, message.seq)
        if ident in self._seen:
            self.duplicates += 1
            log.info("dropped a duplicate demonstration %s", ident)
            return False
        self._seen.add(ident)
        if message.task in self.taken:
            self.late += 1
            return False
        records = self.pending.setdefault(message.task, [])
        if records and not np.array_equal(records[0].time, message.time.astype(np.float64)):
            self.rejected += 1
            log.warning(
                "dropped a demonstration of %s: its %d-point grid is not the task's", message.task, message.time.size
            )
            return False
        records.append(from_message(message))
        self.received += 1
        if len(records) == self.per_task:
            self.ready.append(message.task)
        return True

    def take(self) -> tuple[str, list[DemoRecord]] | None:
        """The oldest ready task and its demonstrations (then closed: later ones are ``late``), or None."""
        if not self.ready:
            return None
        name = self.ready.pop(0)
        self.taken.add(name)
        return name, self.pending.pop(name)

    def counts(self) -> dict[str, int]:
        return {
            "received": self.received,
            "rejected": self.rejected,
            "duplicates": self.duplicates,
            "late": self.late,
        }


class ContinualGenerator:
    """One hypernetwork that learns Meta-World tasks one after another, and its evaluation after each.

    :meth:`learn` fits the task's preprocessing, refuses it (ValueError) when its demonstrations end at no fixed
    offset from the goal, trains it with :func:`~modec.clfd.training.train_task` (the regulariser keeps every
    earlier task) and evaluates every task learned so far: ``dtw[m][l]`` is the mean DTW error over task l's
    demonstrations after task m (metres summed along the warping path of ``points`` points).
    """

    def __init__(self, config: ClfdConfig, method: Literal["euler", "rk4"], seed: int, demo: DemoConfig) -> None:
        self.config, self.method, self.demo = config, method, demo
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.hnet, self.target = build_networks(config)
        self.generator = torch.Generator().manual_seed(seed)
        self.prepared: list[PreparedTask] = []
        self.records: list[list[DemoRecord]] = []
        self.dtw: list[list[float]] = []
        self.seconds: list[float] = []
        self.iterations: list[int] = []

    @property
    def task_names(self) -> list[str]:
        return [p.name for p in self.prepared]

    def learn(
        self,
        records: Sequence[DemoRecord],
        on_step: Callable[[int, float | None], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> list[float]:
        """Learn one new task from ``records``; the mean DTW error of every task learned so far, in order."""
        prepared = prepare_task(to_task(records))
        equilibrium_offset(prepared.preprocessing, self.demo.max_offset_spread_m)  # refuses before training
        (task_log,) = train_task(
            [self.hnet],
            self.target,
            prepared,
            self.config.train,
            emb_std=self.config.hypernet.task_emb_std,
            generators=[self.generator],
            method=self.method,
            on_step=on_step,
            should_stop=should_stop,
        )
        self.prepared.append(prepared)
        self.records.append(list(records))
        self.seconds.append(task_log.seconds)
        self.iterations.append(task_log.iterations)
        row = [
            float(np.mean(evaluate_task(self.hnet, self.target, j, p, self.method)[0]))
            for j, p in enumerate(self.prepared)
        ]
        self.dtw.append(row)
        return row

    def message(self, started_at: float) -> GeneratorWeights:
        """The generator as published: version = tasks learned."""
        state = {k: v.detach().cpu().contiguous() for k, v in self.hnet.state_dict().items()}
        tasks = [
            GeneratorTask(
                name=p.name,
                goal_position=np.asarray(p.preprocessing.goal_position, dtype=np.float64),
                position_scale=p.preprocessing.position_scale,
                duration_steps=float(np.mean([r.steps for r in recs])),
                gripper=float(np.mean([r.gripper for r in recs])),
            )
            for p, recs in zip(self.prepared, self.records, strict=True)
        ]
        return GeneratorWeights(
            learner_started_at=started_at,
            version=len(self.prepared),
            published_at=time.time(),
            method=self.method,
            config=json.dumps(config_to_dict(self.config)),
            tasks=tasks,
            tensors=safetensors.torch.save(state),
        )

    def save(self, folder: Path) -> Path:
        """The checkpoint (:func:`modec.clfd.checkpoint.save`) and each task's demonstrations (``demos/<task>.npz``)."""
        for p, recs in zip(self.prepared, self.records, strict=True):
            path = folder / "demos" / f"{p.name}.npz"
            path.parent.mkdir(parents=True, exist_ok=True)
            arrays = {
                "positions": p.task.positions,
                "time": np.stack([r.time for r in recs]),
                "goal": np.stack([r.goal for r in recs]),
                "steps": np.array([r.steps for r in recs]),
            }

            def write(f: IO[bytes], arrays: dict[str, np.ndarray] = arrays) -> None:
                np.savez(f, allow_pickle=True, **arrays)  # allow_pickle given (its default): no array is taken for it

            atomic_write(path, write, fsync=False)
        return save(folder / "generator.safetensors", self.hnet, self.config, self.prepared, method=self.method)

    def summary(self) -> dict[str, Any]:
        """JSON-safe: ``dtw_mean[m][l]`` (None above the diagonal, "inf" for a diverged rollout), the
        demonstrations' own spread per task (the DTW of their mean against each, for scale) and the ratio of
        every task's last DTW to its DTW right after it was learned (1.0: nothing forgotten)."""
        n = len(self.prepared)
        matrix = [[_number(self.dtw[m][j]) if j <= m else None for j in range(n)] for m in range(n)]
        points = self.prepared[0].task.num_steps if self.prepared else self.demo.points
        return {
            "tasks": self.task_names,
            "dtw_mean": matrix,
            "dtw_unit": f"m, summed along the warping path of {points}-point trajectories",
            "demonstration_spread": [demonstration_spread(p.task) for p in self.prepared],
            "dtw_last_over_first": [
                _number(self.dtw[-1][j] / self.dtw[j][j]) if self.dtw[j][j] > 0 else None for j in range(n)
            ],
            "train_seconds": [round(s, 2) for s in self.seconds],
            "iterations": self.iterations,
            "target_params": self.target.num_params,
            "hypernet_params": sum(p.numel() for p in self.hnet.parameters()),
        }


def _number(x: float) -> float | str:
    return float(x) if math.isfinite(x) else "inf"


# ====================================================================== the driver's parts


@dataclass(frozen=True, eq=False)
class DrivenTask:
    """What the driver needs of one learned task: its generated field and its hand <-> state map."""

    name: str
    theta: Tensor
    offset: np.ndarray  # equilibrium relative to the goal (m)
    scale: float
    duration_steps: float
    gripper: float


@dataclass(frozen=True, eq=False)
class Generator:
    version: int
    hnet: nn.Module
    target: VectorField
    method: str
    tasks: dict[str, DrivenTask]


def load_generator(message: GeneratorWeights, max_offset_spread_m: float = 1.0) -> Generator:
    """Rebuild the hypernetwork of ``message`` and generate every task's field once; ValueError if they mismatch."""
    config = config_from_dict(json.loads(message.config))
    if config.target.state_dim != 3:
        raise ValueError(f"the generator's target has {config.target.state_dim}-d states; the driver needs 3")
    with torch.random.fork_rng(devices=[]):
        hnet, target = build_networks(config)
    for _ in message.tasks:
        hnet.add_task()
    try:
        hnet.load_state_dict(safetensors.torch.load(message.tensors), strict=True)
    except Exception as exc:  # safetensors raises SafetensorError for damaged bytes, torch RuntimeError for shapes
        raise ValueError(f"generator version {message.version}: tensors do not fit its config: {exc}") from exc
    tasks = {}
    with torch.no_grad():
        for i, t in enumerate(message.tasks):
            prep = Preprocessing(t.goal_position, None, t.position_scale, None)
            offset = equilibrium_offset(prep, max_offset_spread_m)
            theta = hnet.generate(i).detach()
            tasks[t.name] = DrivenTask(t.name, theta, offset, t.position_scale, t.duration_steps, t.gripper)
    return Generator(message.version, hnet, target, message.method, tasks)


def field_units(target: VectorField) -> UnitCatalog:
    """One field evaluation as a unit, priced from its layers' shapes, and the per-decision overhead.

    Every generated weight is one linear op; an sNODE's ICNN V runs three times per evaluation (V at the state, at
    the origin, and its closed-form gradient, a backward pass of the same shapes), then the projection.
    """
    ops: list[Op] = []
    for spec in target.specs:
        if not spec.is_bias:
            out_features, in_features = spec.shape
            ops += [linear(in_features, out_features)] * (3 if spec.name.startswith("V.") else 1)
    if isinstance(target, StableNodeField):
        ops.append(Op("mul", 2 * target.state_dim, "projection"))
    return catalog([Unit(OVERHEAD_UNIT, calls=1), Unit(FIELD_UNIT, tuple(ops))])


class GeneratorPolicy:
    """The learned trajectory generator as an acting policy (:class:`modec.policies.base.ActingPolicy`).

    ``task_names`` are the env's tasks in its one-hot order; each must be in the generator. :meth:`reset` at every
    episode start (the clock counts the episode's steps). See the module docstring for the state, clock and action.
    """

    name = "clfd-generator"

    def __init__(self, generator: Generator, task_names: Sequence[str], gain: float = 1.0) -> None:
        missing = [n for n in task_names if n not in generator.tasks]
        if missing:
            raise ValueError(f"generator version {generator.version} has not learned {missing}")
        self.generator, self.gain = generator, gain
        self.network = generator.hnet
        self.units = field_units(generator.target)
        self.tasks = [generator.tasks[n] for n in task_names]
        self.executed = {"base": {OVERHEAD_UNIT: 1, FIELD_UNIT: EVALUATIONS[generator.method]}}
        self.episode_step = 0

    def reset(self) -> None:
        self.episode_step = 0

    def waypoint(self, task: DrivenTask, hand: np.ndarray, goal: np.ndarray, step: int) -> np.ndarray:
        """The next hand position: one ODE step of the task's field from the hand's state at the clock of ``step``."""
        y = torch.as_tensor((hand - goal - task.offset) / task.scale, dtype=torch.float32)
        t = min(step / task.duration_steps, 1.0)
        grid = torch.tensor([t, t + 1.0 / task.duration_steps])
        target = self.generator.target
        with torch.no_grad():
            y_next = odeint(lambda tt, yy: target(task.theta, yy, tt), y, grid, self.generator.method)[-1]
        return goal + task.offset + task.scale * y_next.numpy().astype(np.float64)

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        start = time.perf_counter()
        task = self.tasks[int(np.argmax(obs[STATE_DIM:]))]
        hand, goal = obs[HAND].astype(np.float64), obs[GOAL].astype(np.float64)
        waypoint = self.waypoint(task, hand, goal, self.episode_step)
        self.episode_step += 1
        action = np.empty(4, dtype=np.float32)
        action[:3] = np.clip(self.gain * (waypoint - hand) / ACTION_SCALE_M, -1.0, 1.0)
        action[3] = task.gripper
        wall_ms = (time.perf_counter() - start) * 1e3
        return PolicyOutput(action, ExecutionTrace(self.executed, {"base": wall_ms}, self.units))

    def smallest_units(self) -> dict[str, dict[str, int]]:
        return self.executed
