"""Evaluation actors: ``modec eval``'s, one emulated device over grid cells, and the evaluator of
a training run. Both run deterministic episodes (the mean action, no learning) on chosen goals.

Goals: for evaluation seed ``e`` of a run seeded ``s``, every task runs the variations
``modec.envs.sample_goals(s, e, tasks, goals)`` of the env seeded ``modec.envs.eval_env_seed(s, e)``
(apart from every training actor's), in order; an episode stops at its first success. The
training run's evaluator visits the tasks round-robin in one env; ``modec eval``'s actor runs
every task in a lane of its own, the lanes in lockstep (:mod:`modec.acting.lockstep`: one policy
call decides every running lane's step), and lists a cell's episodes in the same order (each
task's first goal, then each one's second, ...). ``modec eval``'s cells use
evaluation seeds 0, 1, ...; the evaluator during training uses ``TRAINING_EVAL_SEED``, so the
goals the best checkpoint is picked on are not those ``modec eval`` scores it on.

The evaluation actor fetches a run's weights over Zenoh as a training actor does (``modec eval``
serves them), then for every cell (a constraint spec and an evaluation seed) takes constraints
from the budget service under the cell's own stream id, runs goals x tasks episodes and reports
what each cell recorded (every episode's task, variation, goal position, success and steps) in its
summary part.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from modec.acting.budget_client import BudgetClient
from modec.acting.lockstep import LockstepRollout
from modec.acting.rollout import Rollout, full_latency_ms
from modec.emulation.devices import COMPONENTS, get_profile
from modec.encoders.frozen import EncodedEnv, encoding_ms, observation_env
from modec.envs import N_VARIATIONS, TRAINING_EVAL_SEED, MultiTaskEnv, eval_env_seed, resolve_tasks, sample_goals
from modec.errors import ConfigError, TransportError
from modec.policies import EnvSpec, get_builder
from modec.reporting.telemetry import Telemetry
from modec.runtime import Startup
from modec.settings import TrainingEvalGroup
from modec.stats import wilson
from modec.wire.codec import decode_or_none, encode
from modec.wire.keys import Keys
from modec.wire.models import EvalReport, EvalRequest, Weights
from modec.wire.transport import Transport
from modec.wire.weights import WeightsApplier
from services.actor.settings import ActorSettings

log = logging.getLogger(__name__)


def evaluation_env(
    settings: ActorSettings, task_ids: list[int], eval_seed: int, goals: int, background: bool = False
) -> MultiTaskEnv | EncodedEnv:
    """The env of evaluation seed ``eval_seed`` of the run (``settings.seed``): the run's tasks
    (their one-hot) visiting ``task_ids``, each on its ``goals`` sampled variations in order, an
    episode ending at its first success; every simulator built now, or on a thread from now
    (``background``: the same envs, see :meth:`MultiTaskEnv.build_all`)."""
    env = MultiTaskEnv(
        resolve_tasks(settings.tasks),
        task_ids,
        seed=eval_env_seed(settings.seed, eval_seed),
        max_episode_steps=settings.max_episode_steps,
        obs=settings.obs,
        image_size=settings.net.image_size,
        goals=sample_goals(settings.seed, eval_seed, task_ids, goals),
        end_on_success=True,
    )
    env.build_all(background=background)
    return observation_env(env, settings.encoder)


def evaluation_lanes(
    settings: ActorSettings, task_ids: list[int], eval_seed: int, goals: int
) -> list[MultiTaskEnv | EncodedEnv]:
    """:func:`evaluation_env`'s episodes, one env per task (a lane each, for lockstep): a task's
    goals and simulator do not depend on the other tasks of the env (:func:`sample_goals` and
    :func:`~modec.envs.task_seed` go by task id), so its lane runs the same episodes."""
    return [evaluation_env(settings, [task_id], eval_seed, goals) for task_id in task_ids]


class EvalCell(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    stream: str = Field(description="the cell's budget stream id")
    constraint: str = Field(description="the cell's budget spec, as given")
    seed: int = Field(ge=0)


class EvalActorSettings(ActorSettings):
    """An evaluation actor (``modec eval`` starts these): deterministic episodes over grid cells."""

    cells: list[EvalCell] = Field(default=[], description="the grid cells this actor runs")
    visit: list[str] = Field(default=[], description="tasks (of --tasks) its episodes visit; empty means all")
    goals: int = Field(
        default=10, ge=1, le=N_VARIATIONS, description="goals per task in each cell and seed (goals x tasks episodes)"
    )


class EvalActorService:
    def __init__(self, settings: EvalActorSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport = settings, transport
        self.keys = Keys(settings.run_id)
        torch.set_num_threads(settings.torch_threads)
        self.device = get_profile(settings.device)
        self.task_names = resolve_tasks(settings.tasks)  # the run's: they fix the one-hot
        visit = [resolve_tasks(t)[0] for t in settings.visit] or list(self.task_names)
        missing = [t for t in visit if t not in self.task_names]
        if missing:
            raise ConfigError(f"tasks {missing} are not among the run's tasks {list(self.task_names)}")
        self.task_ids = [self.task_names.index(t) for t in visit]
        self.rejected = 0
        self.env_spec = EnvSpec.of_settings(settings)
        self.builder = get_builder(settings.policy).configure(settings)
        self.policy = self.builder.build_policy(self.env_spec, settings.net, settings.device, settings.seed)
        self.weights = WeightsApplier(self.policy.network)

    def _fetch_weights(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.s.weights_timeout_s
        while not stop.is_set() and self.weights.version < 0:
            for payload in self.transport.request_sync(self.keys.weights(), b"", timeout=1.0):
                weights = decode_or_none(payload, Weights, self.keys.weights())
                if weights is None:
                    self.rejected += 1
                else:
                    self.weights.load(weights, first=True)
            if self.weights.version < 0 and time.monotonic() > deadline:
                raise TransportError(f"no weights on {self.keys.weights()} within {self.s.weights_timeout_s:g} s")

    def _cell(self, cell: EvalCell, lanes: list[MultiTaskEnv | EncodedEnv], stop: threading.Event) -> dict:
        for env in lanes:
            env.rewind()  # every cell of one seed runs its goals from the first, as on fresh envs
        rollout = LockstepRollout(
            lanes,
            self.policy,
            self.device,
            episodes=[self.s.goals] * len(lanes),
            seed=eval_env_seed(self.s.seed, cell.seed),
            deterministic=True,
        )
        first = rollout.lanes[0].obs
        full = full_latency_ms(self.policy, self.device, first, np.random.default_rng(0))
        full += encoding_ms(lanes[0], self.device)
        smallest = self.device.nominal_ms(self.policy.smallest_units(), self.policy.units) + encoding_ms(
            lanes[0], self.device
        )
        # a tick takes one constraint per running lane: ask for enough that a chunk outlasts a reply
        budget = BudgetClient(
            self.transport, self.keys, cell.stream, self.s.device, full, default_ms=full, chunk=256 * len(lanes)
        )
        if not budget.prefetch(wait_s=10.0):
            raise TransportError(f"no constraints for {cell.stream} from the budget service")
        record = {
            "device": self.s.device,
            "constraint": cell.constraint,
            "seed": cell.seed,
            "episodes": [],
            "steps": 0,
            "misses": 0,
            "feasible_steps": 0,
            "feasible_misses": 0,
            "executed_fraction_sum": 0.0,
            "components_ms_sum": dict.fromkeys(COMPONENTS, 0.0),
            "latency_ms": [],
            "smallest_network_ms": round(smallest, 4),
            "full_network_ms": round(full, 4),
            "max_episode_steps": self.s.max_episode_steps,
            "budget_default_steps": 0,
        }
        episodes: list[tuple[int, int, dict]] = []  # (goal index, lane, episode)
        components = record["components_ms_sum"]
        while (active := rollout.active) and not stop.is_set():
            constraints = [budget.next(rollout.episode_started(lane), lane) for lane in active]
            for r in rollout.step(active, constraints):
                feasible = r.constraint_ms >= smallest
                record["steps"] += 1
                record["misses"] += int(r.deadline_miss)
                record["feasible_steps"] += int(feasible)
                record["feasible_misses"] += int(r.deadline_miss and feasible)
                record["executed_fraction_sum"] += r.executed_fraction
                for c, v in r.latency.as_dict().items():
                    if c in components:
                        components[c] += v
                record["latency_ms"].append(round(r.latency.total_ms, 4))
                if r.done:
                    episode = {
                        **r.goal.as_dict(),
                        "success": bool(r.success),
                        "steps": r.episode_steps,  # an episode stops at its first success: its steps to success
                        "return": round(r.episode_return, 3),
                    }
                    episodes.append((r.episode, r.lane, episode))
        # in the order one env visiting the tasks round-robin would run them
        record["episodes"] = [e for _, _, e in sorted(episodes, key=lambda item: item[:2])]
        record["budget_default_steps"] = budget.default_steps
        return record

    def run(self, stop: threading.Event) -> dict:
        token = self.transport.announce(self.keys.alive("actor", self.s.actor_id))
        lanes: list[MultiTaskEnv | EncodedEnv] = []
        try:
            self._fetch_weights(stop)
            log.info(
                "eval actor %s: %d cells x %d goals x %d tasks",
                self.s.actor_id,
                len(self.s.cells),
                self.s.goals,
                len(self.task_ids),
            )
            cells = []
            # cells of one evaluation seed share its goals: one env per seed, rewound for each cell
            for cell in sorted(self.s.cells, key=lambda c: c.seed):
                if stop.is_set():
                    break
                if not lanes or cells[-1]["seed"] != cell.seed:
                    for env in lanes:
                        env.close()
                    lanes = evaluation_lanes(self.s, self.task_ids, cell.seed, self.s.goals)
                started = time.monotonic()
                cells.append(self._cell(cell, lanes, stop))
                log.info("cell %s (%s): %.1f s", cell.stream, cell.constraint, time.monotonic() - started)
        finally:
            token.close()
            for env in lanes:
                env.close()
        return {
            "actor_id": self.s.actor_id,
            "device": self.s.device,
            "policy": self.s.policy,
            "policy_version": self.weights.version,
            "cells": cells,
        }


class EvaluatorSettings(ActorSettings, TrainingEvalGroup):
    """The evaluator of a training run (``modec up`` starts it): the learner's weights on held-out goals."""


class EvaluatorService:
    """Evaluates each version the learner asks for (the newest, when several wait) with the mean
    action, on the run's own held-out goals (``--eval.goals`` per task, drawn by the run's seed and
    ``TRAINING_EVAL_SEED``, the same at every evaluation so that versions compare), each episode
    ending at its first success; reports success with its Wilson interval."""

    def __init__(self, settings: EvaluatorSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport = settings, transport
        self.keys = Keys(settings.run_id)
        torch.set_num_threads(settings.torch_threads)
        self.device = get_profile(settings.device)
        self.task_names = resolve_tasks(settings.tasks)
        n_tasks = len(self.task_names)
        # --eval.episodes: the first N of the goals x tasks episodes (more goals per task if N needs them)
        self.episodes = settings.eval.episodes or settings.eval.goals * n_tasks
        self.goals = min(N_VARIATIONS, max(settings.eval.goals, math.ceil(self.episodes / n_tasks)))
        # its simulators are built beside the run (issue 24: the ten builds held its start for 38 s);
        # the first request comes thousands of steps later, and an episode waits for its task's build
        self.env = evaluation_env(settings, list(range(n_tasks)), TRAINING_EVAL_SEED, self.goals, background=True)
        builder = get_builder(settings.policy).configure(settings)
        env_spec = EnvSpec.of_settings(settings)
        self.policy = builder.build_policy(env_spec, settings.net, settings.device, settings.seed)
        # the full network's latency does not depend on what it sees: a blank observation leaves the env unused
        blank = np.zeros(self.env.obs_dim, dtype=np.uint8 if self.env.pixels else np.float32)
        full = full_latency_ms(self.policy, self.device, blank, np.random.default_rng(0))
        full += encoding_ms(self.env, self.device)
        self.budget = BudgetClient(transport, self.keys, settings.actor_id, settings.device, full, default_ms=full)
        self.reports = 0
        self.rejected = 0
        self.superseded = 0  # requests left for a newer one that waited with them
        self.last_steps = 0  # env steps of the last evaluation
        self.startup = Startup()  # run_process sets the process's own
        wilson(0, 1)  # imports statsmodels (about 2 s) now rather than in the first evaluation

    def _evaluate(self, request: EvalRequest) -> EvalReport:
        from modec.wire.weights import load_policy_state

        load_policy_state(self.policy.network, request.tensors)
        # the same episodes every time (tasks and goals), so that evaluations compare versions
        self.env.rewind()
        seed = eval_env_seed(self.s.seed, TRAINING_EVAL_SEED)
        rollout = Rollout(self.env, self.policy, self.device, seed=seed, deterministic=True)
        returns, steps, misses = [], 0, 0
        while rollout.stats.episodes < self.episodes:
            r = rollout.step(self.budget.next(rollout.episode_started), request.version)
            steps, misses = steps + 1, misses + int(r.deadline_miss)
            if r.terminated or r.truncated:
                returns.append(rollout.stats.last_return)
        episodes, successes = rollout.stats.episodes, rollout.stats.successes
        self.last_steps = steps
        rate = successes / episodes
        lo, hi = wilson(successes, episodes)
        return EvalReport(
            learner_started_at=request.learner_started_at,
            version=request.version,
            env_steps=request.env_steps,
            episodes=episodes,
            success_rate=rate,
            success_lo=min(lo, rate),
            success_hi=max(hi, rate),
            mean_return=float(np.mean(returns)),
            miss_rate=misses / max(steps, 1),
        )

    def run(self, stop: threading.Event) -> dict:
        requests = self.transport.subscribe(self.keys.eval_request())
        token = self.transport.announce(self.keys.alive("evaluator", self.s.actor_id))
        self.startup.mark("serving")  # the learner asks once it sees this announcement
        self.budget.prefetch(wait_s=2.0)
        try:
            while not stop.is_set():
                samples = requests.drain() or ([first] if (first := requests.get(timeout=0.2)) is not None else [])
                decoded = [decode_or_none(s.payload, EvalRequest, s.key) for s in samples]
                self.rejected += decoded.count(None)
                valid = [d for d in decoded if d is not None]
                if not valid:
                    continue
                request = max(valid, key=lambda r: (r.learner_started_at, r.version))
                for older in (r for r in valid if r is not request):  # only the newest is worth evaluating
                    self.superseded += 1
                    log.info(
                        "dropped the eval request of version %d: %d waited with it", older.version, request.version
                    )
                started = time.monotonic()
                try:
                    report = self._evaluate(request)
                except ValueError as exc:  # weights that do not load (another network, NaN): not evaluated
                    self.rejected += 1
                    log.warning("dropped the eval request of version %d: %s", request.version, exc)
                    continue
                self.transport.put(self.keys.eval_report(), encode(report))
                self.reports += 1
                log.info(
                    "version %d at %d steps: success %.2f [%.2f, %.2f] of %d episodes (%d steps), return %.1f, "
                    "misses %.3f (%.1f s)",
                    report.version,
                    report.env_steps,
                    report.success_rate,
                    report.success_lo,
                    report.success_hi,
                    report.episodes,
                    self.last_steps,
                    report.mean_return,
                    report.miss_rate,
                    time.monotonic() - started,
                )
        finally:
            token.close()
            requests.close()
            self.env.close()
        return {
            "actor_id": self.s.actor_id,
            "reports": self.reports,
            "rejected": self.rejected,
            "superseded": self.superseded,
        }
