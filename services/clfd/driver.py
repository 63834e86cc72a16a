"""The driver service (``modec clfd driver``): the learned generator acts on an emulated device under the
budget's constraints.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from modec.acting.budget_client import BudgetClient
from modec.acting.metrics import ActorMetrics
from modec.acting.rollout import Rollout
from modec.clfd.demos import (
    GOAL,
    HAND,
)
from modec.clfd.stream import Generator, GeneratorPolicy, load_generator
from modec.emulation.devices import get_profile
from modec.envs import MultiTaskEnv, resolve_tasks
from modec.errors import TransportError
from modec.reporting.dashboard import entity
from modec.reporting.telemetry import Telemetry
from modec.sources import Loaded
from modec.wire.codec import decode_or_none
from modec.wire.keys import Keys
from modec.wire.models import GeneratorWeights
from modec.wire.transport import Transport
from services.clfd.runtime import DRIVER, run_role
from services.clfd.settings import (
    ClfdDriverSettings,
)

log = logging.getLogger("modec.clfd")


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


def run_driver(loaded: Loaded[ClfdDriverSettings]) -> int:
    return run_role(loaded, DRIVER, loaded.settings.actor_id, ClfdDriverService)
