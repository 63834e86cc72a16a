"""The actor service: one emulated device acting in Meta-World and streaming to the learner."""

from __future__ import annotations

import logging
import secrets
import threading
import time

import numpy as np
import torch

from modec.acting.batching import TransitionBatcher
from modec.acting.budget_client import BudgetClient
from modec.acting.metrics import ActorMetrics
from modec.acting.outbox import Outbox, outbox_capacity
from modec.acting.rollout import Rollout, full_latency_ms
from modec.emulation.devices import COMPONENTS, get_profile
from modec.encoders.frozen import encoding_ms, observation_env
from modec.envs import MultiTaskEnv, assign_tasks, resolve_tasks
from modec.errors import TransportError
from modec.imitation.config import LearningPlan
from modec.policies import EnvSpec, get_builder
from modec.reporting.telemetry import Telemetry
from modec.runtime import PartFile, Startup
from modec.wire.codec import decode_or_none, encode
from modec.wire.keys import Keys
from modec.wire.models import ActorStats, Credits, Weights
from modec.wire.transport import Transport
from modec.wire.weights import WeightsApplier
from services.actor.settings import ActorSettings

log = logging.getLogger(__name__)


class ActorService:
    """Steps until ``settings.steps`` env steps are done (or ``stop``), then reports."""

    def __init__(self, settings: ActorSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        self.keys = Keys(settings.run_id)
        torch.set_num_threads(settings.torch_threads)
        torch.manual_seed(settings.seed * 7919 + settings.actor_index)
        seed = settings.seed * 1000 + settings.actor_index  # env and latency-jitter streams
        task_names = resolve_tasks(settings.tasks)
        task_ids = assign_tasks(task_names, settings.n_actors, settings.actor_index, settings.task_split)
        self.env = MultiTaskEnv(
            task_names,
            task_ids,
            seed=seed,
            max_episode_steps=settings.max_episode_steps,
            cut_after_success=settings.cut_after_success,
            obs=settings.obs,
            image_size=settings.net.image_size,
        )
        self.tasks_env = self.env  # its other tasks are built beside the steps, after the first (issue 24)
        self.env = observation_env(self.env, settings.encoder)  # --encoder: the policy sees latents
        self.device = get_profile(settings.device)
        builder = get_builder(settings.policy).configure(settings)
        env_spec = EnvSpec.of_env(self.env)
        self.policy = builder.build_policy(env_spec, settings.net, settings.device, seed)
        self.weights = WeightsApplier(self.policy.network)
        self.rollout = Rollout(self.env, self.policy, self.device, seed=seed, experts=True)  # every row labelled
        self.learning = LearningPlan.of(settings)
        self.rollout.mean_action = self.learning.dagger
        self.full_latency_ms = full_latency_ms(self.policy, self.device, self.rollout.obs, np.random.default_rng(0))
        self.full_latency_ms += encoding_ms(self.env, self.device)
        self.budget = BudgetClient(
            transport,
            self.keys,
            settings.actor_id,
            settings.device,
            self.full_latency_ms,
            default_ms=settings.default_constraint_ms or self.full_latency_ms,
        )
        self.incarnation = secrets.token_hex(4)  # a restarted actor is a new stream to the learner
        self.batcher = TransitionBatcher(
            builder.spec(env_spec, settings.net),
            settings.actor_id,
            settings.device,
            settings.policy,
            settings.transition_batch,
            settings.transition_max_delay_ms / 1e3,
            incarnation=self.incarnation,
        )
        self.metrics = ActorMetrics(telemetry, settings.actor_id)
        self.outbox = Outbox(outbox_capacity(settings.offline_steps), settings.resend_after_s)
        self.learner_started_at: float | None = None  # of the learner whose credits came last
        self.learner_heard_at = time.monotonic()
        self.learner_restarts_seen = 0
        self.offline_steps_taken = 0  # env steps beyond the grant while the learner was down
        self.outbox_full_waits = 0  # loop turns spent waiting for acknowledgements to free the outbox
        self.part = PartFile(None)  # run_process sets the real one
        self.startup = Startup()  # run_process sets the process's own
        self.granted = 0
        self.transitions_sent = 0
        self.transition_bytes_sent = 0  # encoded batches, first sends only
        self.deadline_misses = 0
        self.expert_steps = 0  # steps that executed the expert's action (DAgger)
        self.rejected = 0
        self.credit_wait_s = 0.0
        self.stepping_s = 0.0  # from the first step to the last, credit waits included

    # ---------------------------------------------------------------- learner messages
    def _apply_weights(self, weights_sub) -> None:
        received = [decode_or_none(sample.payload, Weights, sample.key) for sample in weights_sub.drain()]
        applied = self.weights.offer(received)
        if applied is not None:
            now = time.time()
            delay_ms = max(0.0, (now - applied.published_at) * 1e3)
            self.metrics.weights_applied(self.rollout.env_step, applied.version, delay_ms, now)

    @property
    def policy_version(self) -> int:
        """Version of the weights acting now; -1 before the first."""
        return self.weights.version

    def _read_credits(self, credits_sub, timeout: float | None = None) -> None:
        samples = credits_sub.drain()
        if not samples and timeout:
            first = credits_sub.get(timeout)
            samples = [first] if first is not None else []
        for sample in samples:
            c = decode_or_none(sample.payload, Credits, sample.key)
            if c is None:
                self.rejected += 1
                continue
            if c.actor_id != self.s.actor_id:
                self.rejected += 1
                log.warning("dropped credits for %r on %s (this is %s)", c.actor_id, sample.key, self.s.actor_id)
                continue
            if c.incarnation != self.incarnation:
                continue  # meant for an earlier process of this actor
            self.learner_heard_at = time.monotonic()
            if c.learner_started_at != self.learner_started_at:
                if self.learner_started_at is not None and c.learner_started_at < self.learner_started_at:
                    continue  # a late message of a learner that was replaced
                if self.learner_started_at is not None:  # a restarted learner: send it what it may lack
                    self.learner_restarts_seen += 1
                    log.info("the learner restarted; resending %d unacknowledged batches", len(self.outbox))
                    self.outbox.resend(self._send)
                self.learner_started_at = c.learner_started_at
            self.granted = max(self.granted, c.granted_env_steps)
            self.outbox.ack(c.acked_seq)

    def _learner_down(self) -> bool:
        return time.monotonic() - self.learner_heard_at > self.s.learner_timeout_s

    def _may_step(self) -> bool:
        """Room in the outbox (back-pressure: what is not acknowledged is held), and within the
        grant, or within --offline-steps beyond it while the learner is down."""
        if self.outbox.rows + self.s.transition_batch > self.outbox.capacity_rows:
            self.outbox_full_waits += 1
            return False
        if not self.s.flow_control:
            return True
        if self.rollout.env_step < self.granted:
            return True
        return self._learner_down() and self.rollout.env_step < self.granted + self.s.offline_steps

    def _initial_weights(self, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.s.weights_timeout_s
        while not stop.is_set() and self.policy_version < 0:
            for payload in self.transport.request_sync(self.keys.weights(), b"", timeout=1.0):
                weights = decode_or_none(payload, Weights, self.keys.weights())
                if weights is None:
                    self.rejected += 1
                elif self.weights.load(weights, first=True):  # fetched on joining: no delivery delay
                    self.metrics.weights_started(self.rollout.env_step, weights.version, time.time())
            if self.policy_version < 0:
                if time.monotonic() > deadline:
                    raise TransportError(
                        f"no weights from the learner on {self.keys.weights()} within "
                        f"{self.s.weights_timeout_s:g} s; is the learner running on the same run_id?"
                    )
                self._publish_stats(done=False)
                stop.wait(0.2)

    # ---------------------------------------------------------------- outputs
    def _send(self, payload: bytes) -> None:
        self.transport.put(self.keys.transitions(self.s.actor_id), payload)

    def _publish(self) -> None:
        batch = self.batcher.take(resend_from=self.outbox.resend_from)
        if batch is not None:
            payload = encode(batch)
            self._send(payload)
            self.outbox.add(batch.seq, batch.size, payload)  # held until the learner persists it
            if not self.transitions_sent:
                log.info("actor %s sent its first %d transitions", self.s.actor_id, batch.size)
            self.transitions_sent += batch.size
            self.transition_bytes_sent += len(payload)

    def _resend_if_due(self) -> None:
        if self.outbox.due() and not self._learner_down():
            log.info("no acknowledgement for %.0f s: resending %d batches", self.s.resend_after_s, len(self.outbox))
            self.outbox.resend(self._send)

    def _wait_for_acks(self, stop: threading.Event, credits_sub, started: float) -> None:
        """A finished actor stays until the learner has persisted everything it sent."""
        deadline = time.monotonic() + (2.0 if stop.is_set() else self.s.ack_timeout_s)
        last_stats = 0.0
        while len(self.outbox) and time.monotonic() < deadline:
            self._read_credits(credits_sub, timeout=0.1)
            self._resend_if_due()
            if time.monotonic() - last_stats > self.s.stats_every_s:
                self._publish_stats(done=True)
                last_stats = time.monotonic()
            self.part.maybe(lambda: self.summary(time.monotonic() - started))
            if stop.is_set():
                deadline = min(deadline, time.monotonic() + 2.0)
        if len(self.outbox):
            log.warning(
                "actor %s exits with %d transitions unacknowledged (the learner did not persist them in time)",
                self.s.actor_id,
                self.outbox.rows,
            )

    def _publish_stats(self, done: bool) -> None:
        stats = ActorStats(
            actor_id=self.s.actor_id,
            incarnation=self.incarnation,
            device=self.s.device,
            env_step=self.rollout.env_step,
            target_env_steps=self.s.steps,
            episodes=self.rollout.stats.episodes,
            transitions_sent=self.transitions_sent,
            deadline_misses=self.deadline_misses,
            budget_default_steps=self.budget.default_steps,
            policy_version=self.policy_version,
            success_rate=self.rollout.stats.success_rate,
            done=done,
        )
        self.transport.put(self.keys.actor_stats(self.s.actor_id), encode(stats))

    # ---------------------------------------------------------------- the loop
    def run(self, stop: threading.Event) -> dict:
        s = self.s
        weights_sub = self.transport.subscribe(self.keys.weights())
        credits_sub = self.transport.subscribe(self.keys.credits(s.actor_id))
        wake = threading.Event()  # set by either subscription when something arrives
        weights_sub.notify(wake)
        credits_sub.notify(wake)
        token = self.transport.announce(self.keys.alive("actor", s.actor_id))
        started = time.monotonic()
        self.part.write(self.summary(0.0))  # a process killed at any point leaves its part
        try:
            self._initial_weights(stop)
            self.budget.prefetch(wait_s=2.0)
            log.info(
                "actor %s on %s starts: full latency %.2f ms, policy version %d",
                s.actor_id,
                s.device,
                self.full_latency_ms,
                self.policy_version,
            )
            emulated_s, wall_start = 0.0, time.monotonic()
            last_stats = time.monotonic()
            while self.rollout.env_step < s.steps and not stop.is_set():
                self._apply_weights(weights_sub)
                self.part.maybe(lambda: self.summary(time.monotonic() - started))
                self._read_credits(credits_sub)  # credits and acknowledgements
                self._resend_if_due()
                if not self._may_step():
                    self._publish()  # the learner needs what we have before it grants or acknowledges more
                    waited = time.monotonic()
                    # woken by credits or by new weights, whichever comes first (weights are applied
                    # at the top of the loop, not after the wait: weight delivery p99, issue 9)
                    wake.wait(0.05)
                    wake.clear()
                    self._read_credits(credits_sub)
                    self.credit_wait_s += time.monotonic() - waited
                    if time.monotonic() - last_stats > s.stats_every_s:
                        self._publish_stats(done=False)
                        last_stats = time.monotonic()
                    continue
                self.offline_steps_taken += int(s.flow_control and self.rollout.env_step >= self.granted)
                episodes_before = self.rollout.stats.episodes
                constraint = self.budget.next(self.rollout.episode_started)
                if self.learning.dagger:  # beta: the share of steps the expert's action is executed
                    self.rollout.expert_share = self.learning.imitation.beta_at(self.rollout.env_step)
                record = self.rollout.step(constraint, self.policy_version)
                if "first_step" not in self.startup.phases:
                    self.startup.mark("first_step")
                    # the other tasks' simulators now (10 builds were 28 s of a 32 s start here; started
                    # after the first step, they do not slow the other processes' starts either)
                    self.tasks_env.build_all(background=True)
                self.deadline_misses += int(record.deadline_miss)
                self.expert_steps += int(record.expert_acted)
                self.metrics.record(record)
                if self.rollout.stats.episodes > episodes_before:
                    self.metrics.episode_end(
                        record.env_step,
                        self.rollout.stats.last_return,
                        self.rollout.stats.last_success,
                    )
                self.batcher.add(record)
                if self.batcher.due():
                    self._publish()
                if s.realtime:
                    emulated_s += constraint / 1e3  # one control period per step
                    ahead = emulated_s - (time.monotonic() - wall_start)
                    if ahead > 0:
                        stop.wait(ahead)
                if time.monotonic() - last_stats > s.stats_every_s:
                    self._publish_stats(done=False)
                    self.metrics.flush()
                    last_stats = time.monotonic()
            self.stepping_s = time.monotonic() - wall_start
            self._publish()
            self._publish_stats(done=True)
            self._wait_for_acks(stop, credits_sub, started)
        finally:
            self.metrics.flush()
            token.close()
            weights_sub.close()
            credits_sub.close()
            self.env.close()
        return self.summary(time.monotonic() - started)

    def summary(self, elapsed_s: float) -> dict:
        delays = self.metrics.weight_apply_ms
        apply = np.asarray(list(delays.values()) or [0.0])
        return {
            "actor_id": self.s.actor_id,
            "incarnation": self.incarnation,
            "restart": self.s.restart,
            "device": self.s.device,
            "policy": self.s.policy,
            "env_steps": self.rollout.env_step,
            "transitions_sent": self.transitions_sent,
            "transitions_acked": self.transitions_sent - self.outbox.rows - self.outbox.dropped_rows,
            "transitions_unacked": self.outbox.rows,
            "offline_dropped": self.outbox.dropped_rows,
            "offline_steps_taken": self.offline_steps_taken,
            "batches_resent": self.outbox.resends,
            "outbox_full_waits": self.outbox_full_waits,
            "learner_restarts_seen": self.learner_restarts_seen,
            "deadline_misses": self.deadline_misses,
            "deadline_miss_rate": round(self.deadline_misses / max(1, self.rollout.env_step), 4),
            "episodes": self.rollout.stats.episodes,
            "success_rate": round(self.rollout.stats.success_rate, 4),
            "learning": self.learning.mode,
            "expert_steps": self.expert_steps,
            "latency_ms": self.metrics.latency_percentiles(),
            "full_network_latency_ms": round(self.full_latency_ms, 4),
            "latency_components": list(COMPONENTS),
            "latency_mean_ms": self.metrics.component_means(),
            "obs": "latent" if self.s.encoder is not None else self.s.obs,
            "encoder": None if self.s.encoder is None else str(self.s.encoder),
            "obs_dim": self.env.obs_dim,
            "bytes_per_transition": round(self.transition_bytes_sent / max(1, self.transitions_sent), 1),
            "weight_versions_applied": self.weights.applied,
            "final_policy_version": self.policy_version,
            "weight_apply_delay_ms": {
                "p50": round(float(np.percentile(apply, 50)), 3),
                "max": round(float(apply.max()), 3),
            },
            "weight_applied_at_by_version": {str(v): t for v, t in self.metrics.weight_applied_at.items()},
            "budget_samples_received": self.budget.received,
            "budget_default_steps": self.budget.default_steps,
            "budget_preset": self.budget.preset,
            "messages_rejected": self.rejected + self.weights.rejected + self.budget.rejected,
            "credit_wait_s": round(self.credit_wait_s, 3),
            "elapsed_s": round(elapsed_s, 3),
            "stepping_s": round(self.stepping_s, 3),
            "env_steps_per_s": round(self.rollout.env_step / max(self.stepping_s, 1e-9), 2),
        }
