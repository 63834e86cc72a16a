"""The learner service: one replay buffer fed by all actors, the policy's updates, weights and
credits out. It is the same for every policy: the builder says what to train and when."""

from __future__ import annotations

import logging
import shutil
import threading
import time
from pathlib import Path

import safetensors.torch
import torch

from modec.envs import resolve_tasks
from modec.errors import ConfigError
from modec.files import read_json, write_json_atomic
from modec.learning.checkpoint import flatten_state, load_checkpoint, save_checkpoint, unflatten_state
from modec.learning.eval_requests import EVAL_FIGURES, TrainingEvaluation
from modec.learning.flow_control import CreditController, TrainingPlan, progress_of
from modec.learning.ingest import Ingest, replay_rows, stream_of
from modec.learning.replay import ReplayBuffer
from modec.learning.replay_log import ReplayLog, audit
from modec.learning.schedule import Schedule
from modec.policies import EnvSpec, get_builder
from modec.reporting.dashboard import LEARNER_WEIGHTS_VERSION, learner_figure_path, learner_styles, learner_system_path
from modec.reporting.telemetry import Telemetry
from modec.reservoir import Recent
from modec.runtime import Heartbeats, PartFile, Startup, run_figures
from modec.wire.codec import decode, decode_or_none, encode
from modec.wire.keys import Keys, actor_id_of
from modec.wire.models import ActorStats, Credits, EvalReport, LearnerStats, TransitionBatch, Weights
from modec.wire.transport import Sample, Subscription, Transport
from modec.wire.weights import policy_state_bytes
from services.learner.settings import LearnerSettings

log = logging.getLogger(__name__)

# At the stop, the most the learner spends finishing a device fit under way before its last
# checkpoint: modec up gives a stopping child 60 s before it kills it, and a killed learner writes
# no checkpoint at all (an adapter fit takes 10 to 25 s of one core here).
FINISH_FIT_S = 20.0


def checkpoint_log_records(directory: Path) -> int | None:
    """The replay log position recorded by the checkpoint in ``directory`` (None: none there)."""
    record = read_json(directory / "checkpoint.json")
    try:
        return int(record["metadata"]["log_records"])
    except (TypeError, KeyError, ValueError):
        return None


class LearnerService:
    """Runs until ``stop``; publishes weights every K updates; checkpoints and resumes."""

    def __init__(self, settings: LearnerSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        self.part = PartFile(None)  # run_process sets the real one
        self.startup = Startup()  # run_process sets the process's own
        self.keys = Keys(settings.run_id)
        torch.set_num_threads(settings.torch_threads)
        torch.manual_seed(settings.seed)
        self.config = settings.sac  # the preset with any --sac.* overrides laid over it
        self.env = EnvSpec.of_settings(settings)
        self.builder = builder = get_builder(settings.policy).configure(settings)
        self.figures = run_figures(settings.policy, settings.learning)
        telemetry.style(learner_styles(self.figures))
        self.spec = builder.spec(self.env, settings.net)
        # the learner owns its copy of the acting network (what gets trained and published)
        self.learner = builder.build_learner(self.env, settings.net, self.config, settings.seed)
        self.plan = TrainingPlan(self.learner.schedules)
        self.replay = ReplayBuffer(self.spec, self.config.buffer_size, seed=settings.seed)
        self.ingest = Ingest(self.spec, settings.policy)
        self.credits = CreditController(self.plan, settings.credit_chunk, debt_spread=settings.restart_debt_spread)
        self.started_at = time.time()  # weights order by (started_at, version): a restart outranks
        self.version = 0
        self.published_at: Recent[int, float] = Recent(1000)  # the newest versions -> unix time published
        self.versions_published = 0
        self.actors: dict[str, ActorStats] = {}
        self.stats_rejected = 0
        self._weights_payload = b""
        self._weights_lock = threading.Lock()
        self.checkpoint_dir = settings.folder / "learner"
        self.evaluation = TrainingEvaluation(settings.eval.every, self.started_at)
        self.resumed_from: int | None = None
        self.recovered_from_log = 0  # batches read back from the replay log on resume
        self.log_audit: dict = {}  # the log read back once at the end: rows stored twice
        self._update_seconds = 0.0
        self.serving = Heartbeats()  # the longest the loop, credits and stats went quiet (issue 24)
        self._last_ack = self._last_stats = time.monotonic()  # when the chores were done last
        self._evaluator_seen = False
        self._updates_at_last = 0
        log_dir = self.checkpoint_dir / "replay-log"
        if not settings.resume and log_dir.exists():
            log.warning("not resuming: the replay log in %s is discarded", log_dir)
            shutil.rmtree(log_dir)
        self.log = ReplayLog(log_dir, fsync=settings.replay_log_fsync)
        self._log_kept_from = 0  # log records the oldest checkpoint kept has not seen
        self._queue_dropped_logged = 0
        self._transitions: Subscription | None = None  # the transitions queue, while running
        self._acked: dict[str, int] = {}  # stream -> acked_seq last sent
        self._seen: dict[str, tuple[str, str, float]] = {}  # stream -> (actor, incarnation, last batch at)
        if settings.resume:
            self._resume()
        self.received_before = self.ingest.total  # from the checkpoint and the log, when resumed
        # the updates lost since the checkpoint are owed: paid while the fleet collects (flow_control)
        self.credits.forgive(self.credits.owed_at_resume(self._done(), self.ingest.total))

    @property
    def updates(self) -> int:
        """Gradient updates done over every schedule, across resumes (checkpointed by the learner)."""
        return self.learner.updates

    def _done(self) -> dict[str, int]:
        return {s.name: self.learner.done(s.name) for s in self.plan.schedules}

    def _updates_due(self) -> int:
        return sum(self.plan.due(self.ingest.total, len(self.replay)).values())

    # ---------------------------------------------------------------- weights
    def _publish_weights(self) -> None:
        weights = Weights(
            learner_started_at=self.started_at,
            version=self.version,
            learner_step=self.updates,
            policy=self.s.policy,
            published_at=time.time(),
            tensors=policy_state_bytes(self.learner.network, self.s.weights_wire),
        )
        payload = encode(weights)
        self.published_at[self.version] = weights.published_at
        self.versions_published += 1
        # a restarted learner goes on above every version published (a kill, not a power loss, is the case)
        write_json_atomic(self.checkpoint_dir / "version.json", {"published": self.version}, fsync=False)
        times = {"learner_step": self.updates, "policy_version": self.version}
        self.telemetry.scalar(LEARNER_WEIGHTS_VERSION, self.version, times)
        with self._weights_lock:
            self._weights_payload = payload
        self.transport.put(self.keys.weights(), payload)

    def _serve_weights(self, _key: str, _payload: bytes) -> bytes | None:
        with self._weights_lock:
            return self._weights_payload or None

    # ---------------------------------------------------------------- checkpoints
    def _checkpoint(self) -> None:
        """Learner state and counters; the replay is the log's (written as batches came)."""
        tensors, tree = flatten_state(self.learner.state_dict())
        meta = {
            "learner": tree,
            "version": self.version,
            "updates": self.updates,
            "ingest": self.ingest.counters(),
            "log_records": self.log.records,
            "replay_rng": self.replay.rng.bit_generator.state,
            "granted": dict(self.credits.granted),
            **self._identity(),
            "evaluation": self.evaluation.state(),
        }
        self.checkpoint_dir.mkdir(parents=True, exist_ok=True)
        previous = checkpoint_log_records(self.checkpoint_dir)  # the one that becomes previous/
        save_checkpoint(self.checkpoint_dir, tensors, meta, keep_previous=True)
        self._log_kept_from = previous if previous is not None else self.log.records
        self.log.retain(self.config.buffer_size, self._log_kept_from)
        self.last_checkpoint_at = time.monotonic()

    def _identity(self) -> dict:
        """What a checkpoint must agree on with the learner that resumes from it: what shapes the
        networks and the replay (rates, learning rates and what is trained may change)."""
        identity = {
            "policy": self.s.policy,
            "obs_dim": self.env.obs_dim,
            "obs_norm": self.s.obs_norm,
            "net": self.s.net.model_dump(mode="json"),
            "sac": self.config.model_dump(mode="json", include={"critic_hidden", "buffer_size"}),
        }
        shapes = self.builder.identity()  # what of the policy's own settings shapes its networks
        if shapes:
            identity[self.s.policy] = shapes
        return identity

    def _resume(self) -> None:
        """The last checkpoint (if any), then the replay log: the newest rows into the replay,
        and what came after the checkpoint into the counters."""
        loaded = load_checkpoint(self.checkpoint_dir)
        from_record = self.log.first_record
        if loaded is not None:
            from_record = self._load_checkpoint(*loaded)
        if from_record < self.log.first_record:
            raise ConfigError(
                f"the checkpoint in {self.checkpoint_dir} needs replay log records from {from_record}, "
                f"the log starts at {self.log.first_record}; use another --out or --no-resume"
            )
        replay_from = self.log.start_of_last(self.config.buffer_size)
        for index, payload in self.log.read(min(from_record, replay_from)):
            if index >= from_record:  # after the checkpoint: counted again
                rows = self.ingest.restore(payload)
                self.recovered_from_log += 1
                self.learner.observe(rows)  # the running statistics had not seen them either
            else:
                rows = replay_rows(decode(payload, TransitionBatch))
            if index >= replay_from:
                self.replay.add(rows)
        published = read_json(self.checkpoint_dir / "version.json")
        published = int(published.get("published", -1)) if isinstance(published, dict) else -1
        if published >= 0:
            self.version = max(self.version, published + 1)  # above every version the dead learner published
        self._log_kept_from = from_record
        if loaded is not None or self.log.records:
            self.resumed_from = self.updates
            log.info(
                "resumed from %s: %d updates, version %d, %d transitions in replay (%d batches from the log)",
                self.checkpoint_dir,
                self.updates,
                self.version,
                len(self.replay),
                self.recovered_from_log,
            )

    def _load_checkpoint(self, tensors: dict, meta: dict) -> int:
        """Load a checkpoint's learner state and counters; return the log record it had reached."""
        for name, value in self._identity().items():
            theirs = meta.get(name)
            if theirs != value:
                if isinstance(value, dict) and isinstance(theirs, dict):  # name the fields that differ
                    differ = sorted(k for k in value.keys() | theirs.keys() if value.get(k) != theirs.get(k))
                    theirs = {k: theirs.get(k) for k in differ}
                    value = {k: value.get(k) for k in differ}
                raise ConfigError(
                    f"the checkpoint in {self.checkpoint_dir} was made with {name}={theirs!r}, this learner "
                    f"has {value!r}; use the same settings (tasks, policy, net, sac), another --out, "
                    "or --no-resume"
                )
        if "learner" not in meta or "log_records" not in meta:
            raise ConfigError(
                f"the checkpoint in {self.checkpoint_dir} was written by an older modec; "
                "use another --out or --no-resume"
            )
        self.learner.load_state_dict(unflatten_state(tensors, meta["learner"]))
        self.version = int(meta["version"])  # updates come back with the SAC state
        self.ingest.load_counters(meta["ingest"])
        self.credits.granted.update(meta["granted"])
        self.replay.rng.bit_generator.state = meta["replay_rng"]
        self.evaluation.restore(meta.get("evaluation", {}))
        return int(meta["log_records"])

    # ---------------------------------------------------------------- the loop
    def _take(self, sample: Sample) -> None:
        rows = self.ingest.accept(sample, self.version)
        if rows is not None:
            self.log.append(sample.payload, len(rows["reward"]))  # persisted before it is acknowledged
            self.replay.add(rows)
            self.learner.observe(rows)
            self.ingest.stored(time.time())
        if self.ingest.last_stream is not None:  # taken or dropped as a repeat: acknowledge it
            self._seen[self.ingest.last_stream] = time.monotonic()
            self.ingest.last_stream = None

    def _take_transitions(self, subscription: Subscription) -> None:
        for sample in subscription.drain(limit=256):
            self._take(sample)

    def _take_stats(self, subscription: Subscription) -> None:
        for sample in subscription.drain():
            stats = decode_or_none(sample.payload, ActorStats, sample.key)
            if stats is not None and stats.actor_id != actor_id_of(sample.key):
                log.warning("dropped stats of %r that arrived on %s", stats.actor_id, sample.key)
                stats = None
            if stats is None:
                self.stats_rejected += 1
                continue
            self.actors[stats.actor_id] = stats
            # heard from: acknowledge it even if it sent nothing since a restart (a finished actor
            # waiting for its acknowledgements learns of this learner and resends)
            self._seen[stream_of(stats.actor_id, stats.incarnation)] = time.monotonic()

    def _grant(self, resend: bool = False) -> None:
        """Credits to the current incarnation of each running actor, counted on its own stream.

        ``resend`` repeats every current grant (they are cumulative, so repeats are harmless):
        a lost credits message must not leave an actor waiting forever.
        """
        active = {stream_of(a, st.incarnation): st for a, st in self.actors.items() if not st.done}
        progress = {
            s: progress_of(self.ingest.received_by_stream[s], st.env_step, self.credits.granted.get(s, 0))
            for s, st in active.items()
        }
        changed = self.credits.grant(progress, self._done(), set(active), received_total=self.ingest.total)
        if resend:
            changed = self.credits.resend(list(active))
        for stream in changed:
            self._send_credits(stream)

    def _acknowledge(self, resend: bool = False) -> None:
        """Tell each stream which of its batches are persisted (``resend``: also the unchanged
        ones heard from in the last minute, in case an acknowledgement was lost)."""
        now = time.monotonic()
        for stream, seen_at in list(self._seen.items()):
            acked = self.ingest.next_seq.get(stream, 0)
            if acked > self._acked.get(stream, 0) or (resend and now - seen_at < 60.0):
                self._send_credits(stream)
            elif now - seen_at > 600.0:
                del self._seen[stream]  # a stream long gone: stop looking at it

    def _send_credits(self, stream: str) -> None:
        self.serving.beat("credits")
        actor_id, incarnation = stream.rsplit("/", 1)
        acked = self.ingest.next_seq.get(stream, 0)
        credits = Credits(
            actor_id=actor_id,
            incarnation=incarnation,
            granted_env_steps=self.credits.granted.get(stream, 0),
            acked_seq=acked,
            learner_started_at=self.started_at,
        )
        self._acked[stream] = acked
        self.transport.put(self.keys.credits(actor_id), encode(credits))

    def _update(self, schedule: Schedule, log_every: int) -> None:
        started = time.perf_counter()
        info = self.learner.update(schedule, self.replay.sample(schedule.batch_size, schedule.columns))
        self._update_seconds += time.perf_counter() - started
        if self.learner.done(schedule.name) % log_every == 0:
            times = {"learner_step": self.updates, "policy_version": self.version}
            plots = self.figures.get(schedule.name, {})
            for name, value in info.items():
                plot, _unit = plots.get(name, ("other", ""))
                self.telemetry.scalar(learner_figure_path(schedule.name, plot, name), value, times)
        if self.updates % self.config.weights_every == 0:
            self.version += 1
            self._publish_weights()
        if self.config.checkpoint_every and self.updates % self.config.checkpoint_every == 0:
            self._checkpoint()

    def _maintain(self, finish: bool = False) -> bool:
        """The learner's own upkeep between updates (MoDeC fits device adapters here); ``finish``:
        the fit under way run to its end instead (at the stop, before the last checkpoint)."""
        # a fit runs in slices of at most 50 ms a call (background), between the loop's updates
        if finish:
            figures = self.learner.finish_fit(FINISH_FIT_S)
        else:
            figures = self.learner.maintain(self.replay, dict(self.ingest.received_by_device), background=True)
        if figures:
            times = {"learner_step": self.updates, "policy_version": self.version}
            plots = self.figures.get("adapter", {})
            for name, value in figures.items():
                plot, _unit = plots.get(name, ("other", ""))
                self.telemetry.scalar(learner_figure_path("adapter", plot, name), value, times)
            self.version += 1  # the adapters are part of what the actors run
            self._publish_weights()
        return bool(figures)

    def _evaluations(self, reports: Subscription) -> None:
        """Ask for an evaluation when one is due; keep what came back, and the best weights."""
        if self.evaluation.due(self.ingest.total) and self._evaluator_ready():
            request = self.evaluation.request(self.version, self.ingest.total, policy_state_bytes(self.learner.network))
            self.transport.put(self.keys.eval_request(), encode(request))
        for sample in reports.drain():
            report = decode_or_none(sample.payload, EvalReport, sample.key)
            if report is None:
                self.evaluation.rejected += 1
                continue
            best = self.evaluation.take(report)
            times = {"learner_step": self.updates, "policy_version": report.version}
            for name in ("success_rate", "mean_return", "miss_rate"):
                self.telemetry.scalar(
                    learner_figure_path("eval", EVAL_FIGURES[name][0], name), getattr(report, name), times
                )
            if best is not None:
                tensors = safetensors.torch.load(best)
                meta = {"kind": "acting", "version": report.version, **self.evaluation.best, **self._identity()}
                save_checkpoint(self.checkpoint_dir / "best", tensors, meta)
                log.info("best so far: version %d, success %.2f", report.version, report.success_rate)

    def _evaluator_ready(self) -> bool:
        """An evaluator has announced itself (after subscribing to requests): a request published
        before that reached nobody and was never answered, and the run's curve stayed empty."""
        if not self._evaluator_seen:
            alive = self.transport.alive(self.keys.alive_all(), timeout=0.2)
            self._evaluator_seen = any("/alive/evaluator/" in key for key in alive)
        return self._evaluator_seen

    def phase(self) -> str:
        return self.learner.phase(self.ingest.total)

    def _train(self) -> bool:
        """Do due updates, at most ``max_updates_per_loop`` per schedule; True if still behind.

        Between two updates it takes what arrived and grants what the updates earned: an update
        is tens of ms, and neither a transition nor an actor waiting for credits should wait
        for a run of them (collect-to-replay latency and credit waits, issue 9). A pass ends
        after ``max_train_pass_s``, once each schedule has had one update: MoDeC's selector
        update takes 0.5 s here, and eight of each schedule held the loop (its stats and
        acknowledgements) 29 s under load, so that the actors went offline."""
        due = self.plan.due(self.ingest.total, len(self.replay))
        behind = False
        deadline = time.monotonic() + self.s.max_train_pass_s
        for schedule in self.plan.schedules:
            pending = due[schedule.name] - self.learner.done(schedule.name)
            for k in range(min(pending, self.s.max_updates_per_loop)):
                if k and time.monotonic() > deadline:  # the rest of the loop is due: stats, acks, fits
                    behind = True  # (each schedule has one update a pass: none starves)
                    break
                self._update(schedule, log_every=10)
                if self._transitions is not None:
                    self._take_transitions(self._transitions)
                self._grant()
                self._chores()
            behind |= pending > self.s.max_updates_per_loop
        return behind

    def _chores(self) -> None:
        """Acknowledgements and stats when they are due (between two updates too: one update of
        MoDeC's selector is 0.5 s here, and the actors must hear from the learner)."""
        now = time.monotonic()
        if now - self._last_ack >= self.s.ack_every_s:
            self._acknowledge()
            self._last_ack = now
        if now - self._last_stats >= self.s.stats_every_s:
            self._grant(resend=True)
            self._acknowledge(resend=True)
            self._log_system(now - self._last_stats, self.updates - self._updates_at_last)
            self._last_stats, self._updates_at_last = now, self.updates

    def run(self, stop: threading.Event) -> dict:
        transitions = self.transport.subscribe(self.keys.transitions_all(), maxsize=self.s.transition_queue)
        self._transitions = transitions
        actor_stats = self.transport.subscribe(self.keys.actor_stats_all())
        queryable = self.transport.serve(self.keys.weights(), self._serve_weights)
        reports = self.transport.subscribe(self.keys.eval_report())
        token = self.transport.announce(self.keys.alive("learner", "main"))
        self._publish_weights()
        started = last_maintain = self._last_ack = self._last_stats = time.monotonic()
        self.last_checkpoint_at = started
        self._updates_at_last = self.updates
        try:
            while not stop.is_set():
                self.serving.beat("loop", active=self._collecting())
                self.startup.mark("serving")
                section = self.serving.section
                with section("ingest"):
                    self._take_stats(actor_stats)
                    self._take_transitions(transitions)
                with section("train"):
                    behind = self._train()
                self._grant()
                with section("stats"):
                    self._chores()
                now = time.monotonic()
                if self.learner.fitting() is not None or now - last_maintain >= 0.5:
                    with section("maintain"):  # a fit under way: a slice every turn
                        self._maintain()
                if now - last_maintain >= 0.5:
                    with section("evaluations"):
                        self._evaluations(reports)
                    last_maintain = now
                if now - self.last_checkpoint_at >= self.s.checkpoint_every_s:
                    with section("checkpoint"):
                        self._checkpoint()
                with section("part"):
                    self.part.maybe(lambda: self.summary(time.monotonic() - started))
                if not behind:
                    sample = transitions.get(timeout=0.01)  # idle: wait for data, not spin
                    if sample is not None:
                        self._take(sample)
            self._take_stats(actor_stats)
            self._take_transitions(transitions)
            if (fit := self.learner.fitting()) is not None:
                log.info("stopping: finishing the fit of %s (%.0f%% done)", fit["device"], 100 * fit["progress"])
                if not self._maintain(finish=True):
                    log.warning(
                        "stopping: the fit of %s did not end within %.0f s: dropped (a resumed learner fits it again)",
                        fit["device"],
                        FINISH_FIT_S,
                    )
            log.info(
                "stopping: %d updates, %d transitions; writing the checkpoint",
                self.updates,
                self.ingest.total,
            )
            self._checkpoint()
            self._acknowledge()
            log.info("checkpoint written to %s", self.checkpoint_dir)
            self.log_audit = audit(self.log)
        finally:
            self.log.close()
            token.close()
            reports.close()
            queryable.close()
            transitions.close()
            actor_stats.close()
        return self.summary(time.monotonic() - started)

    def _collecting(self) -> bool:
        """Some actor is running (then a quiet loop, credits or stats would hold it up)."""
        return any(not st.done for st in self.actors.values())

    def _log_system(self, seconds: float, updates: int) -> None:
        rate = updates / seconds if seconds > 0 else 0.0
        times = {"learner_step": self.updates, "policy_version": self.version}
        self.telemetry.scalar(learner_system_path("updates_per_s"), rate, times)
        self.telemetry.scalar(learner_system_path("policy_lag_mean"), self.ingest.lag_mean(), times)
        self.telemetry.scalar(learner_system_path("replay_size"), len(self.replay), times)
        self.telemetry.scalar(learner_system_path("transitions_received"), self.ingest.total, times)
        if self._transitions is not None:
            dropped = self._transitions.dropped
            self.telemetry.scalar(learner_system_path("transition_queue_dropped"), dropped, times)
            if dropped > self._queue_dropped_logged:
                log.warning(
                    "dropped %d transition batches: the queue of %d was full (their actors resend them)",
                    dropped - self._queue_dropped_logged,
                    self.s.transition_queue,
                )
                self._queue_dropped_logged = dropped
        stats = LearnerStats(
            learner_step=self.updates,
            transitions_received=self.ingest.total,
            transitions_received_session=self.ingest.total - self.received_before,
            transitions_rejected=self.ingest.rejected,
            updates=self.updates,
            updates_due=self._updates_due(),
            policy_version=self.version,
            updates_per_s=rate,
            phase=self.phase(),
            evaluation_waiting=self.evaluation.waiting(self.ingest.total),
        )
        self.transport.put(self.keys.learner_stats(), encode(stats))
        self.serving.beat("stats")

    def _queue_figures(self) -> dict[str, int]:
        """Back-pressure: batches that waited at most, and dropped because the queue was full
        (not acknowledged, so their actors resend them)."""
        q = self._transitions
        return {
            "capacity": self.s.transition_queue,
            "high_water": q.high_water if q else 0,
            "dropped": q.dropped if q else 0,
        }

    def _ratio(self, schedule: Schedule, received: int) -> dict[str, float]:
        done = self.learner.done(schedule.name)
        return {"configured": schedule.ratio, "achieved": round(done / received, 4) if received else 0.0}

    def _by_task(self) -> dict[str, dict[str, int]]:
        """Rows received per task (by name), in all and per device: how much data each task got."""
        names = resolve_tasks(self.s.tasks)
        out: dict[str, dict[str, int]] = {}
        for key, count in sorted(self.ingest.received_by_device_task.items()):
            device, task = key.rsplit("/", 1)
            name = names[int(task)] if int(task) < len(names) else task
            entry = out.setdefault(name, {"all": 0})
            entry["all"] += count
            entry[device] = count
        return out

    def summary(self, elapsed_s: float) -> dict:
        received = self.ingest.total
        return {
            "transitions_received": received,
            "transitions_received_session": received - self.received_before,
            "transitions_received_by_actor": dict(self.ingest.received),
            "transitions_received_by_stream": dict(self.ingest.received_by_stream),
            "transitions_received_by_task": self._by_task(),
            "transitions_rejected": self.ingest.rejected,
            "messages_rejected": self.ingest.messages_rejected + self.stats_rejected,
            "transition_queue": self._queue_figures(),
            "batches_missing": self.ingest.skipped_batches,  # dropped by their actors: never to come
            "duplicates_dropped": self.ingest.duplicate_rows,
            "duplicate_batches_dropped": self.ingest.duplicate_batches,
            "out_of_order_batches_dropped": self.ingest.out_of_order,
            "replay_log": {
                "records": self.log.records,
                "rows": self.log.rows,
                "bytes": self.log.size_bytes,
                "segments": len(self.log.segments),
                "recovered_batches": self.recovered_from_log,
                **self.log_audit,
            },
            "updates": self.updates,
            "updates_due": self._updates_due(),  # what the replay ratio asks for, given what came
            "updates_per_s": round(self.updates / self._update_seconds, 2) if self._update_seconds else 0.0,
            # the first schedule's (SAC's, for every policy); each schedule's below
            "replay_ratio": self._ratio(self.plan.schedules[0], received),
            "replay_ratio_by_schedule": {s.name: self._ratio(s, received) for s in self.plan.schedules},
            "weight_versions_published": self.versions_published,
            "final_policy_version": self.version,
            "weight_published_at_by_version": {str(v): t for v, t in self.published_at.items()},
            "policy_lag": {"mean": round(self.ingest.lag_mean(), 3), "max": self.ingest.lag_max},
            "transport_latency_ms": self.ingest.transport_percentiles(),
            "transport_latency_after_warmup_ms": self.ingest.transport_steady_percentiles(),
            "collect_to_replay_ms": self.ingest.collect_to_replay_percentiles(),
            "transition_msgs_per_s": round(self.ingest.msgs_per_s(), 2),
            "replay_size": len(self.replay),
            "replay_capacity": self.config.buffer_size,
            "sac_preset": self.s.sac_preset,
            "policy": self.s.policy,
            **self.learner.describe(),
            "updates_by_schedule": self._done(),
            "phase": self.phase(),
            "eval": {"every": self.s.eval.every, "curve": self.evaluation.curve, "best": self.evaluation.best},
            "resumed_from_updates": self.resumed_from,
            # the longest gaps (s) between two turns of the loop, two credit messages and two stats
            # messages while an actor was collecting; the fits that ran beside the loop
            "serving": {**self.serving.figures(), "fitting": self.learner.fitting()},
            "restart_debt": self.credits.debt(),  # env steps owed after restarts, and still exempt
            "checkpoint": str(Path(self.checkpoint_dir) / "checkpoint.json"),
            "elapsed_s": round(elapsed_s, 3),
        }
