"""``modec clfd stream``: continual learning from demonstration as services (seed 001; issue 11, point 5).

Three services, each its own process on a loopback Zenoh peer, and the command that runs them:

* **demonstrator** (``modec clfd demonstrator``): plays Meta-World's scripted expert on its tasks, one task after
  another, and publishes each successful demonstration (:mod:`modec.clfd.demos`) on
  ``actor/<id>/demonstrations``;
* **learner** (``modec clfd learner``): groups the demonstrations by task; when a new task has ``demos_per_task``
  of them it learns it with :func:`modec.clfd.training.train_task` on the one hypernetwork (continual: the
  regulariser keeps every earlier task), evaluates every task learned so far (DTW), checkpoints, and publishes the
  generator (a new version) on ``learner/generator``, also served to late joiners. Bad or duplicate demonstrations
  are counted and dropped;
* **driver** (``modec clfd driver``): the learned trajectory generator acts in Meta-World on an emulated device
  (:class:`GeneratorPolicy` through :class:`modec.rollout.Rollout`): its inference is charged by the device
  profile and judged by the deadline rule against constraints from the budget service, like any policy's;
* **stream** (``modec clfd stream``): starts the budget service, the learner, the demonstrators and the driver,
  waits for the driver's episodes, stops the rest and writes ``summary.json`` into ``--out``.

Driver choices: the hand (``obs[0:3]``) minus the goal (``obs[36:39]``) minus the task's equilibrium offset
(:func:`modec.clfd.demos.equilibrium_offset`), divided by the task's position scale, is the field's state y; the
clock is ``t = min(k / duration_steps, 1)`` at the episode's step k (``duration_steps``: the demonstrations' mean
length, so the generator runs at the demonstrated speed; past it the clock stops at 1 and the attractor keeps
pulling); one step of the learner's ODE method gives the next waypoint, and the action is ``gain x (waypoint -
hand) / 1 cm`` (Meta-World moves its mocap 1 cm per unit action and step), clipped to [-1, 1]. The gripper is the
demonstrations' mean expert effort (a fixed value per task; the generator learns positions only). theta = H(e) is
generated once per generator version, when it arrives, so a decision charges the field alone: one evaluation per
Euler step (four per RK4 step), each priced from the field's layer shapes by the device's cost model (``host``:
the measured wall time of the whole decision). Measured: the hand trails Meta-World's mocap by up to 5 cm at the
demonstrated speed, so once the field has brought the commanded motion to rest the hand still runs on by 1 to 4 cm;
success is Meta-World's (at any step of the episode) and the driver reports the final distance beside the closest.

The parts that need no process (:class:`~modec.clfd.stream.DemoInbox`, :class:`~modec.clfd.stream.
ContinualGenerator`, :func:`~modec.clfd.stream.load_generator`, :class:`~modec.clfd.stream.GeneratorPolicy`) are
:mod:`modec.clfd.stream`; they are tested without processes.
"""

from __future__ import annotations

import logging
import math
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.budget_client import BudgetClient
from modec.clfd.config import ClfdConfig, HypernetConfig, NodeConfig, SNodeConfig, TrainConfig
from modec.clfd.demos import (
    DEFAULT_TASKS,
    GOAL,
    HAND,
    DemoConfig,
    DemoRecord,
    record_demonstrations,
    to_message,
)
from modec.clfd.stream import ContinualGenerator, DemoInbox, Generator, GeneratorPolicy, load_generator
from modec.dashboard import Plot, Style, Tab, actor_color, actor_tab, entity
from modec.devices import get_profile
from modec.envs import MultiTaskEnv, assign_tasks, resolve_tasks
from modec.errors import ConfigError, ModecError, TransportError
from modec.files import read_json, write_json_atomic
from modec.keys import Keys, check_chunk
from modec.rollout import Rollout
from modec.runtime import configure_logging, open_transport, stop_on_signals
from modec.settings import BudgetSpec, CommandSettings, DeviceName, ServiceSettings, TaskSet
from modec.sources import Loaded, record, to_argv
from modec.telemetry import RecordingTelemetry, RerunTelemetry, Telemetry
from modec.transport import Transport
from modec.wire.codec import decode_or_none, encode
from modec.wire.models import GeneratorWeights
from services.actor.metrics import ActorMetrics
from services.budget.settings import BudgetSettings
from services.up import Child, child_environment, die_with_parent, free_ports, stop_children

log = logging.getLogger("modec.clfd")

LEARNER, DEMONSTRATOR, DRIVER = "clfd_learner", "clfd_demonstrator", "clfd_driver"


# ====================================================================== settings


class ClfdNetSettings(BaseModel):
    """The hypernetwork, its target and how each task is trained; small so a task trains in seconds here."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hypernet: Literal["hn", "chn"] = Field(default="hn", description="hypernetwork: hn, or chn (chunked)")
    target: Literal["node", "snode"] = Field(default="snode", description="target: node, or snode (stable NODE)")
    task_emb_dim: int = Field(default=8, ge=1, description="task embedding size")
    hypernet_hidden: list[int] = Field(default=[64, 64], min_length=1, description="hypernetwork hidden widths")
    target_hidden: list[int] = Field(default=[32, 32], min_length=1, description="NODE / sNODE f_hat hidden widths")
    lyapunov_hidden: list[int] = Field(default=[32, 32], min_length=1, description="sNODE V (ICNN) hidden widths")
    chunk_size: int = Field(default=1024, ge=1, description="chunk size of a chn")
    iterations: int = Field(default=500, ge=1, description="training iterations per task (full batch)")
    lr: float = Field(
        default=1e-3,
        gt=0,
        description="Adam learning rate (3e-3 spiked on a second task here; the seed's 5e-5 needs 40k)",
    )
    beta: float = Field(default=5e-3, ge=0, description="weight of the continual regulariser (seed eq. 3.2)")
    method: Literal["euler", "rk4"] = Field(
        default="euler", description="ODE step in training and in the driver (rk4 costs 4 field evaluations)"
    )

    @field_validator("hypernet_hidden", "target_hidden", "lyapunov_hidden")
    @classmethod
    def _positive(cls, value: list[int]) -> list[int]:
        if any(w < 1 for w in value):
            raise ConfigError(f"hidden widths must be positive, got {value}")
        return value

    def config(self) -> ClfdConfig:
        """The :class:`~modec.clfd.config.ClfdConfig` of 3-d goal-relative hand positions."""
        hypernet = HypernetConfig(
            chunked=self.hypernet == "chn",
            task_emb_dim=self.task_emb_dim,
            hidden=tuple(self.hypernet_hidden),
            chunk_emb_dim=self.task_emb_dim,
            chunk_size=self.chunk_size,
        )
        target: NodeConfig | SNodeConfig
        if self.target == "node":
            target = NodeConfig(state_dim=3, hidden=tuple(self.target_hidden))
        else:
            target = SNodeConfig(
                state_dim=3, fhat_hidden=tuple(self.target_hidden), v_hidden=tuple(self.lyapunov_hidden)
            )
        return ClfdConfig(hypernet, target, TrainConfig(iterations=self.iterations, lr=self.lr, beta=self.beta))


class DemoSettings(BaseModel):
    """How a demonstration is recorded and accepted (:class:`modec.clfd.demos.DemoConfig`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    points: int = Field(default=50, ge=2, le=1000, description="points of each demonstration's time grid")
    max_episode_steps: int = Field(default=150, ge=2, le=500, description="steps of each expert episode")
    settle_m: float = Field(default=0.005, gt=0, description="a demonstration ends where the hand stays this close")
    max_offset_spread_m: float = Field(
        default=0.02, gt=0, description="refuse a task whose demonstrations end farther apart than this (m)"
    )

    def config(self) -> DemoConfig:
        return DemoConfig(self.points, self.max_episode_steps, self.settle_m, self.max_offset_spread_m)


class StreamTasks(BaseModel):
    tasks: TaskSet = Field(
        default=",".join(DEFAULT_TASKS), description="Meta-World tasks, in the order they are demonstrated"
    )
    demos_per_task: int = Field(default=5, ge=1, le=64, description="demonstrations the learner learns a task from")
    demo: DemoSettings = Field(default_factory=DemoSettings, description="demonstration recording")


class DriverTuning(BaseModel):
    device: DeviceName = Field(default="orin", description="the device the driver emulates: nano, xavier, orin, host")
    episodes: int = Field(default=10, ge=1, description="driver episodes, round-robin over the tasks")
    driver_max_episode_steps: int = Field(default=200, ge=1, le=500, description="steps of a driver episode")
    gain: float = Field(default=1.0, gt=0, description="action = gain x (waypoint - hand) / 1 cm, clipped")
    weights_timeout_s: float = Field(default=900.0, gt=0, description="how long the driver waits for every task")


class ClfdLearnerSettings(ServiceSettings):
    """The CLfD learner: learns each task once it has its demonstrations (env prefix MODEC_CLFD_LEARNER_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_LEARNER_")

    demos_per_task: int = Field(default=5, ge=1, le=64, description="demonstrations the learner learns a task from")
    demo: DemoSettings = Field(default_factory=DemoSettings, description="demonstration acceptance")
    net: ClfdNetSettings = Field(default_factory=ClfdNetSettings, description="networks and training")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads")


class ClfdDemonstratorSettings(StreamTasks, ServiceSettings):
    """A demonstrator actor: streams expert demonstrations of its tasks (env prefix MODEC_CLFD_DEMONSTRATOR_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_DEMONSTRATOR_")

    actor_id: str = Field(default="demo-0", description="unique actor id (key chunk)")
    actor_index: int = Field(default=0, ge=0, description="this actor's index, for splitting the tasks")
    n_actors: int = Field(default=1, ge=1, description="demonstrators sharing the task set")
    learner_timeout_s: float = Field(default=120.0, gt=0, description="how long to wait for the learner to be up")

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")


class ClfdDriverSettings(DriverTuning, ServiceSettings):
    """The driver actor: the learned generator acts on an emulated device (env prefix MODEC_CLFD_DRIVER_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_DRIVER_")

    actor_id: str = Field(default="driver-0", description="unique actor id (key chunk)")
    tasks: TaskSet = Field(default=",".join(DEFAULT_TASKS), description="the learned tasks to drive")
    default_constraint_ms: float | None = Field(
        default=None, gt=0, description="constraint until the budget service answers; none: the full latency"
    )
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads")

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")


class ClfdStreamSettings(DriverTuning, StreamTasks, CommandSettings):
    """Demonstrators stream Meta-World expert demonstrations to a continual learner; its generator drives an actor."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_STREAM_")

    run_id: str = Field(default="", description="run id; empty means clfd-<date>-<time>-<random>")
    out: Path | None = Field(default=None, description="run folder; none means runs/<run_id>")
    net: ClfdNetSettings = Field(default_factory=ClfdNetSettings, description="networks and training")
    demonstrators: int = Field(default=1, ge=1, le=16, description="demonstrator actors (tasks split round-robin)")
    constraint: BudgetSpec | None = Field(
        default=None, description="the driver's budget spec (e.g. fixed:0.5); none: its device's default preset"
    )
    seed: int = Field(default=0, ge=0, description="master seed")
    host: str = Field(default="127.0.0.1", description="loopback address the peers listen on")
    rerun: bool = Field(default=True, description="log to Rerun (.rrd files under <out>/rerun)")
    timeout_s: float = Field(default=1200.0, gt=0, description="fail the run if the driver has not finished by then")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, value: str) -> str:
        return check_chunk(value, "run_id") if value else value


# ====================================================================== services


def _tabs(driver_ids: Sequence[str]) -> list[Tab]:
    """The stream's dashboard, the same in every process: per driver an actor's tab plus its final distances,
    and the learner's tab."""
    tabs = []
    for driver_id in driver_ids:
        driver = actor_tab(driver_id)
        final = entity("actor", driver_id, "episode", "final_distance_m")
        tabs.append(Tab(driver.name, (*driver.plots, Plot(f"{driver_id}: final distance to goal (m)", (final,)))))
    learner = Tab(
        "clfd learner",
        (
            Plot("training loss per task (eq. 3.10 + regulariser)", (f"{LEARNER}/main/loss/**",)),
            Plot("DTW error per task after each learned task (m, path sum)", (f"{LEARNER}/main/dtw/**",)),
            Plot("demonstrations received, rejected, duplicate", (f"{LEARNER}/main/demonstrations/**",)),
        ),
    )
    return [*tabs, learner]


def _open_telemetry(settings: ServiceSettings, service: str, instance: str) -> Telemetry:
    if not settings.rerun:
        return RecordingTelemetry()
    path = settings.folder / "rerun" / f"{service}-{instance}.rrd"
    telemetry = RerunTelemetry(settings.run_id, rrd_path=path, url=settings.rerun_url)
    telemetry.send_blueprint(_tabs(settings.run_actors or ["driver-0"]))
    return telemetry


def run_role(loaded: Loaded, service: str, instance: str, build: Callable[..., Any]) -> int:
    """The process shell of one service: logging, settings record, signals, Zenoh, Rerun, its summary part.

    (:func:`modec.runtime.run_process` is modec up's: it sends the SAC run's dashboard.)"""
    settings = loaded.settings
    configure_logging(settings.log_level)
    write_json_atomic(settings.folder / "settings" / f"{service}-{instance}.json", record(service, loaded))
    stop = threading.Event()
    stop_on_signals(stop)
    telemetry = _open_telemetry(settings, service, instance)
    try:
        with open_transport(settings) as transport:
            summary = build(settings, transport, telemetry).run(stop)
    finally:
        telemetry.close()
    write_json_atomic(settings.folder / "parts" / f"{service}-{instance}.json", summary)
    return 0


class ClfdLearnerService:
    """Subscribes to every actor's demonstrations, learns each task once it has enough, publishes the generator."""

    def __init__(self, settings: ClfdLearnerSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        torch.set_num_threads(settings.torch_threads)
        self.keys = Keys(settings.run_id)
        self.inbox = DemoInbox(settings.demos_per_task)
        self.generator = ContinualGenerator(
            settings.net.config(), settings.net.method, settings.seed, settings.demo.config()
        )
        self.folder = settings.folder / "learner"
        self.started_at = time.time()
        self.latest: bytes | None = None  # the newest generator, encoded (answers late joiners' queries)
        self.refused: dict[str, str] = {}
        self.learner_step = 0
        self._logged_counts: dict[str, int] = {}

    def run(self, stop: threading.Event) -> dict:
        demos = self.transport.subscribe(self.keys.demonstrations_all())
        queryable = self.transport.serve(self.keys.generator_weights(), lambda _key, _payload: self.latest)
        token = self.transport.announce(self.keys.alive(LEARNER, "main"))
        try:
            while not stop.is_set():
                sample = demos.get(timeout=0.1)
                for s in ([sample] if sample is not None else []) + demos.drain():
                    self.inbox.offer(s.payload, s.key)
                self._log_counts()
                ready = self.inbox.take()
                if ready is not None:
                    self._learn(*ready, stop)
        finally:
            token.close()
            queryable.close()
            demos.close()
        return self.summary()

    def _log_counts(self) -> None:
        counts = self.inbox.counts()
        if counts == self._logged_counts:
            return
        self._logged_counts = counts
        for name, value in counts.items():
            self.telemetry.scalar(
                entity(LEARNER, "main", "demonstrations", name), value, {"learner_step": self.learner_step}
            )

    def _learn(self, name: str, records: list[DemoRecord], stop: threading.Event) -> None:
        log.info("learning %s from %d demonstrations (task %d)", name, len(records), len(self.generator.prepared) + 1)
        loss_path = entity(LEARNER, "main", "loss", name)
        self.telemetry.style({loss_path: Style(f"{name} loss", actor_color(name))})
        offset = self.learner_step

        def on_step(done: int, loss: float | None) -> None:
            self.learner_step = offset + done
            if loss is not None:
                self.telemetry.scalar(loss_path, loss, {"learner_step": self.learner_step})

        try:
            row = self.generator.learn(records, on_step, stop.is_set)
        except ValueError as exc:  # to_task / equilibrium_offset: this task cannot be learned as a goal attractor
            self.refused[name] = str(exc)
            log.warning("refused task %s: %s", name, exc)
            return
        message = self.generator.message(self.started_at)
        for task, value in zip(self.generator.task_names, row, strict=True):
            self.telemetry.scalar(entity(LEARNER, "main", "dtw", task), value, {"policy_version": message.version})
        self.generator.save(self.folder)
        write_json_atomic(self.folder / "summary.json", self.summary(), fsync=False)
        self.latest = encode(message)
        self.transport.put(self.keys.generator_weights(), self.latest)
        log.info("published generator version %d: %s, DTW %s", message.version, self.generator.task_names, row)

    def summary(self) -> dict:
        return {**self.generator.summary(), "demonstrations": self.inbox.counts(), "refused": self.refused}


class ClfdDemonstratorService:
    """Plays the scripted expert on its tasks, one task after another, and publishes every demonstration."""

    def __init__(self, settings: ClfdDemonstratorSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        self.keys = Keys(settings.run_id)
        self.task_names = resolve_tasks(settings.tasks)
        self.task_ids = assign_tasks(self.task_names, settings.n_actors, settings.actor_index)
        self.incarnation = secrets.token_hex(4)
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, dict[str, int]] = {}

    def _wait_for_learner(self, stop: threading.Event) -> None:
        """Publication is not durable: wait for the learner's token (it subscribes before announcing)."""
        deadline = time.monotonic() + self.s.learner_timeout_s
        while not self.transport.alive(self.keys.alive(LEARNER, "main"), timeout=1.0):
            if time.monotonic() > deadline:
                raise TransportError(f"no CLfD learner on run {self.s.run_id!r} within {self.s.learner_timeout_s:g} s")
            if stop.wait(0.2):
                return

    def run(self, stop: threading.Event) -> dict:
        token = self.transport.announce(self.keys.alive(DEMONSTRATOR, self.s.actor_id))
        key = self.keys.demonstrations(self.s.actor_id)
        seed = self.s.seed * 1000 + self.s.actor_index
        try:
            self._wait_for_learner(stop)
            for task_id in self.task_ids:
                name = self.task_names[task_id]

                def publish(demo: DemoRecord, name: str = name) -> None:
                    seq = sum(self.sent.values())
                    self.transport.put(key, encode(to_message(demo, self.s.actor_id, self.incarnation, seq)))
                    self.sent[name] = self.sent.get(name, 0) + 1
                    times = {"env_step": seq}
                    self.telemetry.scalar(entity(DEMONSTRATOR, self.s.actor_id, "demo", "steps"), demo.steps, times)
                    log.info("sent demonstration %d of %s (%d steps)", seq, name, demo.steps)

                try:
                    _, self.dropped[name] = record_demonstrations(
                        self.task_names,
                        task_id,
                        self.s.demos_per_task,
                        seed,
                        self.s.demo.config(),
                        on_record=publish,
                        should_stop=stop.is_set,
                    )
                except ValueError as exc:
                    raise ModecError(str(exc)) from exc
            stop.wait()  # stay connected until stopped: what was sent is not lost with the session
        finally:
            token.close()
        return {"actor_id": self.s.actor_id, "sent": self.sent, "dropped": self.dropped}


class ClfdDriverService:
    """Waits for a generator that knows every task to drive, then acts with it for ``episodes`` episodes."""

    def __init__(self, settings: ClfdDriverSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        torch.set_num_threads(settings.torch_threads)
        self.keys = Keys(settings.run_id)
        self.task_names = resolve_tasks(settings.tasks)
        self.device = get_profile(settings.device)
        self.rejected = 0
        self.deadline_misses = 0
        self.episodes: list[dict] = []
        self.metrics = ActorMetrics(telemetry, settings.actor_id)
        self.final_path = entity("actor", settings.actor_id, "episode", "final_distance_m")

    def _covering(self, payloads: Sequence[bytes], current: int) -> Generator | None:
        """The newest generator among ``payloads`` newer than ``current`` that knows every task, if any."""
        best = None
        for payload in payloads:
            message = decode_or_none(payload, GeneratorWeights, self.keys.generator_weights())
            if message is None:
                self.rejected += 1
                continue
            if message.version <= current or not set(self.task_names) <= {t.name for t in message.tasks}:
                continue
            try:
                best = load_generator(message)
                current = message.version
            except ValueError as exc:
                self.rejected += 1
                log.warning("dropped generator version %d: %s", message.version, exc)
        return best

    def _wait_for_generator(self, stop: threading.Event, sub) -> Generator | None:
        """The first generator that knows every task to drive (asked for, or pushed); None if stopped first."""
        deadline = time.monotonic() + self.s.weights_timeout_s
        while not stop.is_set():
            pushed = [sample.payload for sample in sub.drain()]
            asked = self.transport.request_sync(self.keys.generator_weights(), b"", timeout=1.0)
            generator = self._covering([*asked, *pushed], 0)
            if generator is not None:
                self.metrics.weights_started(0, generator.version, time.time())
                return generator
            if time.monotonic() > deadline:
                break
            stop.wait(0.5)
        if stop.is_set():
            return None
        raise TransportError(
            f"no generator that has learned {list(self.task_names)} within {self.s.weights_timeout_s:g} s"
        )

    def _full_latency_ms(self, policy: GeneratorPolicy, obs: np.ndarray) -> float:
        if not self.device.measured:
            return self.device.nominal_ms(policy.executed, policy.units)
        runs = [policy.act(obs, math.inf).trace.wall_ms["base"] for _ in range(30)]
        policy.reset()
        return float(np.median(runs))

    def run(self, stop: threading.Event) -> dict:
        s = self.s
        token = self.transport.announce(self.keys.alive(DRIVER, s.actor_id))
        sub = self.transport.subscribe(self.keys.generator_weights())
        env = MultiTaskEnv(
            self.task_names, range(len(self.task_names)), s.seed * 1000 + 999, s.driver_max_episode_steps
        )
        started = time.monotonic()
        try:
            generator = self._wait_for_generator(stop, sub)
            if generator is None:
                return {"actor_id": s.actor_id, "episodes": 0, "status": "stopped before a generator came"}
            policy = GeneratorPolicy(generator, self.task_names, s.gain)
            rollout = Rollout(env, policy, self.device, seed=s.seed * 1000 + 999)
            full_ms = self._full_latency_ms(policy, rollout.obs)
            budget = BudgetClient(
                self.transport, self.keys, s.actor_id, s.device, full_ms, s.default_constraint_ms or full_ms
            )
            budget.prefetch(wait_s=2.0)
            log.info(
                "driver %s on %s: generator version %d, full latency %.3f ms",
                s.actor_id,
                s.device,
                generator.version,
                full_ms,
            )
            episode: dict[str, Any] = {}
            while rollout.stats.episodes < s.episodes and not stop.is_set():
                if rollout.episode_started:
                    newer = self._covering([x.payload for x in sub.drain()], policy.generator.version)
                    if newer is not None:  # a newer generator is taken between episodes, never within one
                        policy = GeneratorPolicy(newer, self.task_names, s.gain)
                        rollout.policy = policy
                        self.metrics.weights_started(rollout.env_step, newer.version, time.time())
                    policy.reset()
                    episode = {"deadline_misses": 0, "closest_distance_m": math.inf, "success_step": None}
                constraint = budget.next(rollout.episode_started)
                step = rollout.step(constraint, policy.generator.version)
                self.deadline_misses += int(step.deadline_miss)
                self.metrics.record(step)
                episode["deadline_misses"] += int(step.deadline_miss)
                distance = float(np.linalg.norm(step.next_obs[HAND] - step.next_obs[GOAL]))
                episode["closest_distance_m"] = min(episode["closest_distance_m"], round(distance, 5))
                if step.success and episode["success_step"] is None:
                    episode["success_step"] = policy.episode_step
                if rollout.episode_started:  # this step ended the episode (the env is already reset)
                    self._episode_end(rollout, step, episode, policy)
                    self.metrics.flush()
        finally:
            self.metrics.flush()
            token.close()
            sub.close()
            env.close()
        return self.summary(rollout, budget, full_ms, time.monotonic() - started)

    def _episode_end(self, rollout: Rollout, step: Any, counted: dict[str, Any], policy: GeneratorPolicy) -> None:
        obs, task = step.next_obs, self.task_names[step.task_id]
        hand, goal = obs[HAND].astype(np.float64), obs[GOAL].astype(np.float64)
        equilibrium = goal + policy.generator.tasks[task].offset
        episode = {
            "task": task,
            "success": rollout.stats.last_success,
            "success_step": counted["success_step"],
            "final_distance_m": round(float(np.linalg.norm(hand - goal)), 5),
            "final_equilibrium_error_m": round(float(np.linalg.norm(hand - equilibrium)), 5),
            "closest_distance_m": counted["closest_distance_m"],
            "steps": policy.episode_step,
            "deadline_misses": counted["deadline_misses"],
            "return": round(rollout.stats.last_return, 3),
        }
        self.episodes.append(episode)
        self.metrics.episode_end(step.env_step, rollout.stats.last_return, rollout.stats.last_success)
        self.telemetry.scalar(self.final_path, episode["final_distance_m"], {"env_step": step.env_step})
        log.info(
            "episode %d (%s): success %s, final distance %.4f m",
            len(self.episodes),
            task,
            episode["success"],
            episode["final_distance_m"],
        )

    def summary(self, rollout: Rollout, budget: BudgetClient, full_ms: float, elapsed_s: float) -> dict:
        by_task = {
            name: float(np.mean([e["success"] for e in self.episodes if e["task"] == name]))
            for name in dict.fromkeys(e["task"] for e in self.episodes)
        }
        distances = [e["final_distance_m"] for e in self.episodes] or [math.nan]
        closest = [e["closest_distance_m"] for e in self.episodes] or [math.nan]
        success_steps = [e["success_step"] for e in self.episodes if e["success_step"] is not None] or [math.nan]
        return {
            "actor_id": self.s.actor_id,
            "device": self.s.device,
            "generator_version": rollout.policy.generator.version,  # type: ignore[attr-defined]
            "episodes": rollout.stats.episodes,
            "success_rate": round(rollout.stats.success_rate, 4),
            "success_rate_by_task": by_task,
            "final_distance_m": {
                "mean": round(float(np.mean(distances)), 5),
                "median": round(float(np.median(distances)), 5),
            },
            "closest_distance_m_median": round(float(np.median(closest)), 5),
            "success_step_median": float(np.median(success_steps)),
            "env_steps": rollout.env_step,
            "deadline_misses": self.deadline_misses,
            "deadline_miss_rate": round(self.deadline_misses / max(1, rollout.env_step), 4),
            "latency_ms": self.metrics.latency_percentiles(),
            "latency_mean_ms": self.metrics.component_means(),
            "full_latency_ms": round(full_ms, 4),
            "budget_preset": budget.preset,
            "budget_samples_received": budget.received,
            "budget_default_steps": budget.default_steps,
            "messages_rejected": self.rejected + budget.rejected,
            "elapsed_s": round(elapsed_s, 2),
            "episode_log": self.episodes,
        }


# ====================================================================== the command


def _child_settings(s: ClfdStreamSettings, cls: type[ServiceSettings], **wired: Any) -> ServiceSettings:
    """A child's settings: every setting it shares with the command, then what the command wires."""
    shared = {n: getattr(s, n) for n in cls.model_fields if n in type(s).model_fields and n not in ("config", "out")}
    return cls(**{**shared, **wired})


def plan(s: ClfdStreamSettings, run_id: str, folder: Path, endpoints: Sequence[str]) -> list[tuple[str, str, Any]]:
    """(name, command, settings) of every child in start order: budget, learner, demonstrators, driver."""

    def zenoh(i: int) -> dict:
        return {"mode": "peer", "listen": [endpoints[i]], "connect": list(endpoints[:i])}

    driver_id = "driver-0"
    common = {"run_id": run_id, "out": folder, "run_actors": [driver_id]}
    children: list[tuple[str, str, Any]] = [
        (
            "budget",
            "budget",
            BudgetSettings(
                run_id=run_id,
                out=folder,
                seed=s.seed,
                rerun=False,  # its dashboard is modec up's; the driver logs every constraint it gets
                log_level=s.log_level,
                budget_presets={driver_id: s.constraint} if s.constraint else {},
                zenoh=zenoh(0),
            ),
        ),
        ("learner", "clfd learner", _child_settings(s, ClfdLearnerSettings, **common, zenoh=zenoh(1))),
    ]
    for i in range(s.demonstrators):
        settings = _child_settings(
            s,
            ClfdDemonstratorSettings,
            **common,
            actor_id=f"demo-{i}",
            actor_index=i,
            n_actors=s.demonstrators,
            zenoh=zenoh(2 + i),
        )
        children.append((f"demo-{i}", "clfd demonstrator", settings))
    driver = _child_settings(s, ClfdDriverSettings, **common, actor_id=driver_id, zenoh=zenoh(2 + s.demonstrators))
    children.append((driver_id, "clfd driver", driver))
    return children


def _spawn(name: str, command: str, settings: Any, folder: Path) -> Child:
    log_path = folder / "logs" / f"{name}.log"
    log_file = log_path.open("w")
    process = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *command.split(), *to_argv(settings)],
        env=child_environment(),
        stdout=log_file,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=die_with_parent,  # no orphans (a demonstrator waits to be stopped) if this process dies
    )
    return Child(name, command, process, log_path, log_file)


def _watch(children: Sequence[Child], driver: Child, s: ClfdStreamSettings, stop: threading.Event) -> str | None:
    """Wait for the driver to finish; None when it did, else why the run failed."""
    deadline = time.monotonic() + s.timeout_s
    while not stop.wait(0.25):
        failed = [c for c in children if c.process.poll() not in (None, 0)]
        if failed:
            child = failed[0]
            return f"{child.name} exited with code {child.process.returncode}; last lines:\n{child.tail()}"
        if driver.process.poll() == 0:
            return None
        if time.monotonic() > deadline:
            return (
                f"the driver had not finished after --timeout-s {s.timeout_s:g} s; learner log:\n{children[1].tail()}"
            )
    return "interrupted"


def run_stream(s: ClfdStreamSettings, sources: dict[str, str] | None = None) -> int:
    """Run the stream (module docstring); 0 once the driver has finished its episodes."""
    configure_logging(s.log_level)
    run_id = s.run_id or f"clfd-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
    folder = s.out if s.out is not None else Path("runs") / run_id
    if (folder / "parts").exists() or (folder / "summary.json").exists():
        raise ConfigError(f"{folder} already holds a run; choose another --out or --run-id")
    endpoints = [f"tcp/{s.host}:{p}" for p in free_ports(s.host, 3 + s.demonstrators)]
    children_plan = plan(s, run_id, folder, endpoints)  # every child's settings validated before any starts
    (folder / "logs").mkdir(parents=True, exist_ok=True)
    settings_record = record("clfd stream", Loaded(s, sources or {}))
    settings_record["processes"] = {name: record(cmd, Loaded(c))["settings"] for name, cmd, c in children_plan}
    write_json_atomic(folder / "settings.json", settings_record)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(f"modec clfd stream: run {run_id} -> {folder} ({', '.join(resolve_tasks(s.tasks))})", flush=True)
    started = time.monotonic()
    children: list[Child] = []
    try:
        for name, command, settings in children_plan:
            children.append(_spawn(name, command, settings, folder))
        failure = _watch(children, children[-1], s, stop)
    finally:
        stop_children([c for c in children if c is not children[-1]])  # the demonstrators linger until told
        stop_children(children[-1:])
        for child in children:
            child.log_file.close()
    wall_s = round(time.monotonic() - started, 1)
    summary = _summary(folder, run_id, s, failure, wall_s, children)
    write_json_atomic(folder / "summary.json", summary)
    report = _report(summary)
    (folder / "summary.md").write_text(report + "\n")
    print(report)
    if failure is not None:
        print(f"modec clfd stream: {failure}", file=sys.stderr)
        return 1
    return 0


def _summary(
    folder: Path, run_id: str, s: ClfdStreamSettings, failure: str | None, wall_s: float, children: Sequence[Child]
) -> dict:
    parts = {path.stem: read_json(path) for path in sorted((folder / "parts").glob("*.json"))}
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    return {
        "run_id": run_id,
        "status": "finished" if failure is None else failure.splitlines()[0],
        "wall_s": wall_s,
        "tasks": list(resolve_tasks(s.tasks)),
        "exit_codes": {c.name: c.process.returncode for c in children},
        "learner": parts.get(f"{LEARNER}-main"),
        "driver": parts.get(f"{DRIVER}-driver-0"),
        "demonstrators": [v for k, v in parts.items() if k.startswith(DEMONSTRATOR)],
        "budget": parts.get("budget-main"),
        "files": files,
    }


def _report(summary: dict) -> str:
    lines = [f"run {summary['run_id']}: {summary['status']} in {summary['wall_s']} s"]
    learner = summary.get("learner") or {}
    for m, row in enumerate(learner.get("dtw_mean", [])):
        cells = ", ".join(f"{learner['tasks'][j]} {_fmt(v)}" for j, v in enumerate(row) if v is not None)
        lines.append(f"after task {m + 1} ({learner['tasks'][m]}): DTW {cells}")
    driver = summary.get("driver") or {}
    if driver:
        lines.append(
            f"driver on {driver['device']}: success {driver['success_rate']:.0%} {driver['success_rate_by_task']}, "
            f"final distance {driver['final_distance_m']['median']:.4f} m (median; closest "
            f"{driver['closest_distance_m_median']:.4f} m), "
            f"deadline misses {driver['deadline_miss_rate']:.1%}, latency p50 {driver['latency_ms']['p50']:.3f} ms"
        )
    return "\n".join(lines)


def _fmt(value: float | str) -> str:
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def run_learner(loaded: Loaded[ClfdLearnerSettings]) -> int:
    return run_role(loaded, LEARNER, "main", ClfdLearnerService)


def run_demonstrator(loaded: Loaded[ClfdDemonstratorSettings]) -> int:
    return run_role(loaded, DEMONSTRATOR, loaded.settings.actor_id, ClfdDemonstratorService)


def run_driver(loaded: Loaded[ClfdDriverSettings]) -> int:
    return run_role(loaded, DRIVER, loaded.settings.actor_id, ClfdDriverService)
