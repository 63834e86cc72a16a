"""The services ``modec fuzz`` runs in its own process, its peer and receivers, and the checks that
every service still serves (:mod:`services.commands.fuzz`)."""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from modec.acting.budget_client import BudgetClient
from modec.errors import ConfigError, WireError
from modec.learning.ingest import stream_of
from modec.reporting.progress import FleetProgress
from modec.reporting.telemetry import RecordingTelemetry
from modec.wire import examples
from modec.wire.codec import decode, encode
from modec.wire.examples import budget_chunk, budget_request, eval_report
from modec.wire.keys import Keys
from modec.wire.models import (
    BudgetChunk,
    Credits,
    EvalRequest,
    Weights,
)
from modec.wire.transport import ZenohTransport, zenoh_config
from modec.wire.weights import policy_state_bytes
from services.actor.evaluator import EvaluatorService, EvaluatorSettings
from services.actor.service import ActorService
from services.actor.settings import ActorSettings
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.commands.fuzz_settings import (
    ACTOR,
    CHUNK,
    EVALUATOR,
    FUZZ_ACTOR,
    LAST,
    LATER,
    MARK,
    NET,
    SENTINEL_VERSION,
    SERVICES,
    VALID_VERSION,
    FuzzSettings,
)
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings
from services.process import free_ports

# ---------------------------------------------------------------------------- bookkeeping


class DropLines(logging.Handler):
    """Counts the log lines that name a drop (warnings, or info lines saying "dropped") per phase
    and thread: phases run one after another, so a line belongs to the key being fuzzed."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.phase = ""
        self.lines: Counter[tuple[str, str]] = Counter()
        self.real: Counter[str] = Counter()  # drops of the real actor's own batches, per phase

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if record.levelno < logging.WARNING and "dropped" not in message:
            return
        if f" {ACTOR}/" in message:  # a batch of the real actor lost on the way and resent: not fuzz
            self.real[self.phase] += 1
        else:
            self.lines[(self.phase, record.threadName or "")] += 1

    def count(self, phase: str, thread: Callable[[str], bool]) -> int:
        return sum(n for (p, t), n in self.lines.items() if p == phase and thread(t))


@dataclass
class Receiver:
    """One service's receiver of one key: how it counts drops, what shows a payload it kept."""

    service: str
    counted: Callable[[], int] | None  # None: the receiver counts nothing
    kept: Callable[[], int]
    alive: Callable[[], bool]
    thread: Callable[[str], bool]  # the threads its log lines come from
    answered: Callable[[], int] | None = None  # a queryable that must answer whatever it is asked


@dataclass
class Phase:
    """The hostile payloads of one key, drawn from a valid message, and who listens there."""

    name: str
    key: str
    via: str  # how the receiver gets it: a subscription, a query or a query's reply
    base: Any  # the valid message the payloads break
    send: Callable[[bytes], None]
    receivers: list[Receiver]
    extra: Any = None  # a strategy of more hostile payloads (replays, any query payload)
    # sends a valid message after the hostile ones and says when it is taken: a receiver takes a
    # key's messages in order, so then it has dealt with every hostile one (None: wait until quiet)
    sentinel: Callable[[], Callable[[], bool]] | None = None
    cases: list[Any] = field(default_factory=list)


class Running:
    """A service's ``run(stop)`` on a named thread, its error kept."""

    def __init__(self, name: str, service: Any) -> None:
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(service,), name=f"fuzz-{name}", daemon=True)
        self.thread.start()

    def _run(self, service: Any) -> None:
        try:
            service.run(self.stop)
        except BaseException as exc:  # reported, not raised: the other services go on
            self.error = exc
            logging.getLogger("modec.wire.fuzz").error("%s stopped: %r", self.thread.name, exc)

    def alive(self) -> bool:
        return self.thread.is_alive()


def wait_until(predicate: Callable[[], bool], timeout: float, step: Callable[[], None] = lambda: None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        step()
        if predicate():
            return True
        time.sleep(0.02)
    step()
    return predicate()


def fields_of(model: type, **values: Any) -> dict[str, Any]:
    """``values`` the model has fields for (the fuzz outlives small schema changes)."""
    return {k: v for k, v in values.items() if k in model.model_fields}


# ---------------------------------------------------------------------------- the services under fuzz


class Harness:
    """The four services, the harness's own peer and receivers, the keys, the checks."""

    def __init__(self, s: FuzzSettings, lines: DropLines, run_id: str) -> None:
        self.s, self.lines, self.keys = s, lines, Keys(run_id)
        self.running: dict[str, Running] = {}
        endpoints = [f"tcp/{s.host}:{p}" for p in free_ports(s.host, 5)]
        self.transports: list[ZenohTransport] = []
        for i, endpoint in enumerate(endpoints):  # a full mesh of peers, multicast off
            self.transports.append(ZenohTransport(zenoh_config("peer", listen=[endpoint], connect=endpoints[:i])))
        try:
            self._build(s, run_id)
        except BaseException:
            self._close_transports()
            raise

    def _build(self, s: FuzzSettings, run_id: str) -> None:
        budget_t, learner_t, actor_t, evaluator_t, self.net = self.transports
        common = {"run_id": run_id, "out": s.out / "run", "rerun": False, "seed": s.seed}
        policy = {**common, "tasks": s.tasks, "net": NET}
        self.budget = BudgetService(BudgetSettings(**common), budget_t, RecordingTelemetry())
        self.learner = LearnerService(
            LearnerSettings(**policy, sac_preset="tiny", credit_chunk=64, resume=False, eval={"every": 0}),
            learner_t,
            RecordingTelemetry(),
        )
        self.actor = ActorService(
            ActorSettings(**policy, actor_id=ACTOR, steps=10**9, max_episode_steps=50, transition_batch=16),
            actor_t,
            RecordingTelemetry(),
        )
        self.evaluator = EvaluatorService(
            EvaluatorSettings(**policy, actor_id=EVALUATOR, max_episode_steps=5, eval={"episodes": 1}),
            evaluator_t,
            RecordingTelemetry(),
        )
        # modec up's progress line, and an actor's budget client that only the harness answers
        self.progress = FleetProgress([ACTOR])
        self.progress_kept = 0
        self.subscriptions = [
            self.net.subscribe(self.keys.actor_stats_all()),
            self.net.subscribe(self.keys.learner_stats()),
        ]
        self.replies = Keys(f"{run_id}-replies")
        self.reply_payloads: list[bytes] = []
        self.reply_server = self.net.serve(self.replies.budget(ACTOR), self._reply)
        self.client = BudgetClient(self.net, self.replies, ACTOR, "orin", 10.0, default_ms=10.0)
        self.answered = Counter[str]()
        self.sentinels: set[int] = set()
        self.sentinels_seen: set[int] = set()
        self.sentinel_versions: set[int] = set()

    def __enter__(self) -> Harness:
        return self

    def __exit__(self, *exc: object) -> None:
        for running in self.running.values():
            running.stop.set()
        for running in self.running.values():
            running.thread.join(60)
        for closeable in (self.reply_server, *self.subscriptions):
            closeable.close()
        self._close_transports()

    def _close_transports(self) -> None:
        for transport in reversed(self.transports):
            transport.close()

    # ------------------------------------------------------------ the harness's own receivers
    def _reply(self, _key: str, payload: bytes) -> bytes | None:
        return self.reply_payloads[int(payload)] if payload.isdigit() else None

    def _take_progress(self) -> None:
        """What modec up does every 0.25 s; a hostile payload it kept shows as a marked value."""
        self.progress.take(self.subscriptions[0].drain(), self.subscriptions[1].drain())
        if self.lines.phase == "serving":
            return
        for actor_id, stats in list(self.progress.actors.items()):
            if actor_id == FUZZ_ACTOR and stats.env_step in self.sentinels:
                self.sentinels_seen.add(stats.env_step)
            elif actor_id != ACTOR:
                self.progress_kept += 1
                del self.progress.actors[actor_id]
        learner = self.progress.learner
        if learner is not None and learner.learner_step in self.sentinels:
            self.sentinels_seen.add(learner.learner_step)
        elif learner is not None and learner.learner_step == MARK:
            self.progress_kept += 1
            self.progress.learner = None

    # ------------------------------------------------------------ sentinels: valid, taken in order
    def _sentinel_step(self) -> int:
        """A counter value only this sentinel carries."""
        step = MARK - 1 - len(self.sentinels)
        self.sentinels.add(step)
        return step

    def _sentinel_batch(self) -> Callable[[], bool]:
        from modec.wire.fuzz import sample_batch

        incarnation = f"sentinel{self._sentinel_step()}"
        batch = sample_batch(self.learner.spec, FUZZ_ACTOR, incarnation, seq=0)
        self.net.put(self.keys.transitions(FUZZ_ACTOR), encode(batch))
        return lambda: self.learner.ingest.received_by_stream[stream_of(FUZZ_ACTOR, incarnation)] > 0

    def _sentinel_stats(self) -> Callable[[], bool]:
        step = self._sentinel_step()
        self.net.put(self.keys.actor_stats(FUZZ_ACTOR), encode(actor_stats(FUZZ_ACTOR, env_step=step)))
        taken_by_learner = lambda: getattr(self.learner.actors.get(FUZZ_ACTOR), "env_step", None) == step  # noqa: E731
        return lambda: taken_by_learner() and step in self.sentinels_seen

    def _sentinel_learner_stats(self) -> Callable[[], bool]:
        step = self._sentinel_step()
        self.net.put(self.keys.learner_stats(), encode(learner_stats(step)))
        return lambda: step in self.sentinels_seen

    def _sentinel_report(self) -> Callable[[], bool]:
        version = SENTINEL_VERSION + len(self.sentinel_versions)
        self.sentinel_versions.add(version)
        self.learner.evaluation.pending[version, 0] = policy_state_bytes(self.learner.learner.network)
        self.net.put(self.keys.eval_report(), encode(eval_report(self.learner.started_at, version)))
        return lambda: any(p["version"] == version for p in self.learner.evaluation.curve)

    def _sentinel_credits(self) -> Callable[[], bool]:
        granted = self.actor.granted + 10**6  # beyond what the learner grants meanwhile
        self.net.put(self.keys.credits(ACTOR), encode(self._credits(granted)))
        return lambda: self.actor.granted >= granted

    def _sentinel_weights(self) -> Callable[[], bool]:
        weights = Weights(
            learner_started_at=self.learner.started_at + LATER / 2,  # above the learner's, below the hostile
            version=len(self.sentinels),  # each sentinel newer than the one before
            learner_step=0,
            policy=self.learner.s.policy,
            published_at=time.time(),
            tensors=policy_state_bytes(self.learner.learner.network),
        )
        self._sentinel_step()
        self.net.put(self.keys.weights(), encode(weights))
        return lambda: self.actor.weights.order == (weights.learner_started_at, weights.version)

    def _credits(self, granted: int) -> Any:
        learner_at = getattr(self.actor, "learner_started_at", None) or self.learner.started_at
        values = fields_of(
            Credits,
            actor_id=ACTOR,
            incarnation=self.actor.incarnation,
            granted_env_steps=granted,
            learner_started_at=learner_at,
        )
        return Credits(**values)

    # ------------------------------------------------------------ senders
    def _put(self, key: str) -> Callable[[bytes], None]:
        return lambda payload: self.net.put(key, payload)

    def _query(self, key: str, model: type | None) -> Callable[[bytes], None]:
        def send(payload: bytes) -> None:
            for reply in self.net.request_sync(key, payload, timeout=5.0):
                try:
                    if model is not None:
                        decode(reply, model)
                    self.answered[key] += 1
                except WireError:
                    pass

        return send

    def _send_reply(self, payload: bytes) -> None:
        self.reply_payloads.append(payload)
        index = str(len(self.reply_payloads) - 1).encode()
        self.net.request(self.replies.budget(ACTOR), index, self.client._on_reply, 5.0)

    # ------------------------------------------------------------ the run
    def run(self) -> dict:
        clock = time.monotonic()
        seconds: dict[str, float] = {}

        def lap(name: str) -> None:
            nonlocal clock
            seconds[name] = round(time.monotonic() - clock, 2)
            clock = time.monotonic()

        for name in SERVICES:
            self.running[name] = Running(name, getattr(self, name))
        up = wait_until(
            lambda: len(self.net.alive(self.keys.alive_all())) >= len(SERVICES) and self.actor.policy_version >= 0,
            timeout=120,
        )
        if not up:
            raise ConfigError(f"the services did not come up within 120 s; see {self.s.out / 'fuzz.log'}")
        lap("start")
        phases = sorted(self._phases(), key=lambda p: p.name in LAST)
        self._draw(phases)
        phases = [p for p in phases if p.cases]
        lap("draw")
        rows = []
        for phase in phases:
            rows += self._fuzz(phase)
            lap(phase.name)
        checks = self._serving()
        lap("serving")
        serving = {
            service: all(ok for (svc, _), ok in checks.items() if svc == service) for service in (*SERVICES, "up")
        }
        for row in rows:
            row["serving"] = serving[row["service"]]
            row["ok"] = row["ok"] and row["serving"]
        errors = {name: repr(r.error) for name, r in self.running.items() if r.error is not None}
        failures = [f"{r['service']} on {r['key']}: {r['why']}" for r in rows if r["why"]]
        failures += [f"{svc}: {check} failed" for (svc, check), ok in checks.items() if not ok]
        return {
            "cases": sum(len(p.cases) for p in phases),
            "seed": self.s.seed,
            "families": self.s.families or "all",
            "receivers": rows,
            "serving_checks": {f"{svc}: {check}": ok for (svc, check), ok in checks.items()},
            "service_errors": errors,
            "ok": not failures and not errors,
            "failures": failures,
            # batches the learner's bounded queue dropped (a flood; the fuzz paces itself to stay below)
            "transition_queue_dropped": getattr(getattr(self.learner, "_transitions", None), "dropped", None),
            "seconds": seconds,
        }

    def _phases(self) -> list[Phase]:
        from services.commands.fuzz_phases import fuzz_phases  # it builds on this module's parts

        return fuzz_phases(self)

    def _draw(self, phases: list[Phase]) -> None:
        """``--cases`` split over the phases, each phase's share over its families."""
        from modec.wire.fuzz import applicable, draw_examples, hostile

        wanted = self.s.families
        for index, phase in enumerate(phases):
            share = self.s.cases // len(phases) + int(index < self.s.cases % len(phases))
            families = [f for f in applicable(phase.base, phase.key) if not wanted or f in wanted]
            strategies = [hostile(phase.base, phase.key, [f], self.s.max_depth) for f in families]
            if phase.extra is not None and (not wanted or phase.name != "transitions" or "replay" in wanted):
                strategies.append(phase.extra)
            for i, strategy in enumerate(strategies):  # none: no chosen family applies to this key
                n = share // len(strategies) + int(i < share % len(strategies))
                if n:
                    phase.cases += draw_examples(strategy, n, seed=self.s.seed * 1000 + index * 50 + i)

    def _fuzz(self, phase: Phase) -> list[dict]:
        """Send one phase's payloads, wait for its receivers to take them, report each receiver."""
        self.lines.phase = phase.name
        receivers = phase.receivers
        before = [(r.counted() if r.counted else 0, r.kept(), r.answered() if r.answered else 0) for r in receivers]
        sent = 0
        for start in range(0, len(phase.cases), CHUNK):  # paced: the fuzz is of contents, not of floods
            for case in phase.cases[start : start + CHUNK]:
                phase.send(case.payload)
            sent += len(phase.cases[start : start + CHUNK])
            self._wait_for(phase, before, sent)
        rows = []
        for r, (counted0, kept0, answered0) in zip(receivers, before, strict=True):
            row = {
                "service": r.service,
                "key": phase.key,
                "via": phase.via,
                "model": type(phase.base).__name__ if r.answered is None else "any query payload",
                "sent": sent,
                "counted": None if r.counted is None else r.counted() - counted0 - self._real_drops(phase),
                "logged": self.lines.count(phase.name, r.thread),
                "kept": r.kept() - kept0,
                "alive": r.alive(),
                "families": dict(Counter(c.family for c in phase.cases)),
            }
            if r.answered is not None:
                row["answered"] = r.answered() - answered0
            row["why"] = _why(row)
            row["ok"] = not row["why"]
            rows.append(row)
        return rows

    def _real_drops(self, phase: Phase) -> int:
        """The real actor's batches the learner dropped meanwhile (lost on the way, then resent)."""
        return self.lines.real[phase.name] if phase.name == "transitions" else 0

    def _wait_for(self, phase: Phase, before: list[tuple[int, int, int]], sent: int) -> None:
        """Until the receivers have dealt with ``sent`` payloads: their sentinel is taken, or they
        counted or kept that many, or they stand still (dropping the rest uncounted)."""
        receivers = phase.receivers

        def dealt_with(r: Receiver, counted0: int, kept0: int) -> int:
            counted = r.counted() - counted0 if r.counted else self.lines.count(phase.name, r.thread)
            # a receiver counts a drop, then logs it: a drop counted is dealt with once its line is in too
            counted = min(counted, self.lines.count(phase.name, r.thread))
            return counted + r.kept() - kept0

        if phase.sentinel is not None:
            taken = phase.sentinel()
            self._settle(lambda: taken() or not any(r.alive() for r in receivers), lambda: None, quiet_s=math.inf)
            return
        self._settle(
            lambda: all(
                r.answered is not None or not r.alive() or dealt_with(r, c, k) >= sent
                for r, (c, k, _) in zip(receivers, before, strict=True)
            ),
            lambda: [dealt_with(r, c, k) for r, (c, k, _) in zip(receivers, before, strict=True)],
        )

    def _settle(self, done: Callable[[], bool], progress: Callable[[], Any], quiet_s: float | None = None) -> None:
        """Wait until ``done``, or ``progress`` stands still for ``quiet_s`` (a receiver that drops
        without counting), or ``--settle-s`` passes; modec up's progress line is fed meanwhile."""
        quiet_s = self.s.quiet_s if quiet_s is None else quiet_s
        deadline, last, still_since = time.monotonic() + self.s.settle_s, None, time.monotonic()
        while time.monotonic() < deadline:
            self._take_progress()
            if done():
                return
            now, current = time.monotonic(), progress()
            if current != last:
                last, still_since = current, now
            elif now - still_since > quiet_s:
                return
            time.sleep(0.02)

    def _serving(self) -> dict[tuple[str, str], bool]:
        """After the fuzz, a valid message to every receiver: is each still taken?"""
        from modec.wire.fuzz import sample_batch

        self.lines.phase = "serving"
        k, learner, actor, evaluator = self.keys, self.learner, self.actor, self.evaluator
        started, acting = learner.started_at, policy_state_bytes(learner.learner.network)
        checks: dict[tuple[str, str], Callable[[], bool]] = {}
        batches = learner.ingest.batches[FUZZ_ACTOR]
        self.net.put(k.transitions(FUZZ_ACTOR), encode(sample_batch(learner.spec, FUZZ_ACTOR, secrets.token_hex(4), 0)))
        checks["learner", "a valid batch is taken"] = lambda: learner.ingest.batches[FUZZ_ACTOR] > batches
        answered = self.answered[k.weights()]
        self._query(k.weights(), Weights)(b"")
        checks["learner", "a weights query is answered"] = lambda: self.answered[k.weights()] > answered
        stats = actor_stats(FUZZ_ACTOR, env_step=MARK - 10**6)
        self.net.put(k.actor_stats(FUZZ_ACTOR), encode(stats))
        checks["learner", "valid stats are taken"] = lambda: learner.actors.get(FUZZ_ACTOR) == stats
        checks["up", "valid stats are taken"] = lambda: self.progress.actors.get(FUZZ_ACTOR) == stats
        learner.evaluation.pending[VALID_VERSION, 0] = acting
        self.net.put(k.eval_report(), encode(eval_report(started, VALID_VERSION)))
        checks["learner", "a valid report is taken"] = lambda: any(
            p["version"] == VALID_VERSION for p in learner.evaluation.curve
        )
        answered_budget = self.answered[k.budget(FUZZ_ACTOR)]
        self._query(k.budget(FUZZ_ACTOR), BudgetChunk)(encode(budget_request(FUZZ_ACTOR, start_seq=4096)))
        checks["budget", "a valid query is answered"] = lambda: self.answered[k.budget(FUZZ_ACTOR)] > answered_budget
        newest = Weights(
            learner_started_at=started + 2 * LATER,
            version=1,
            learner_step=0,
            policy=learner.s.policy,
            published_at=time.time(),
            tensors=acting,
        )
        self.net.put(k.weights(), encode(newest))
        checks["actor", "valid weights are applied"] = lambda: actor.weights.order == (newest.learner_started_at, 1)
        granted = actor.granted + 10**6
        self.net.put(k.credits(ACTOR), encode(self._credits(granted)))
        checks["actor", "valid credits are taken"] = lambda: actor.granted >= granted
        received = self.client.received
        self._send_reply(encode(budget_chunk(ACTOR, received)))
        checks["actor", "a valid budget reply is taken"] = lambda: self.client.received > received
        reports = evaluator.reports
        request = EvalRequest(
            learner_started_at=started,
            version=VALID_VERSION + 1,
            env_steps=0,
            tensors=policy_state_bytes(evaluator.policy.network),
        )
        self.net.put(k.eval_request(), encode(request))
        checks["evaluator", "a valid request is evaluated"] = lambda: evaluator.reports > reports
        for name in SERVICES:
            checks[name, "still running"] = self.running[name].alive
        alive = {"up": lambda: True, **{name: self.running[name].alive for name in SERVICES}}
        self._settle(
            lambda: all(check() or not alive[svc]() for (svc, _), check in checks.items()),
            lambda: [check() for check in checks.values()],
            quiet_s=max(10.0, self.s.quiet_s),  # an evaluation takes a few seconds
        )
        return {name: bool(check()) for name, check in checks.items()}


def _why(row: dict) -> str:
    """The first check a receiver failed, or empty."""
    sent = row["sent"]
    if not row["alive"]:
        return "stopped"
    if row["kept"]:
        return f"kept {row['kept']} hostile payload(s)"
    if "answered" in row:
        return "" if row["answered"] == sent else f"answered {row['answered']} of {sent} queries"
    if row["counted"] is None:
        return "counts no dropped payload"
    if row["counted"] < sent:  # more: legitimate traffic dropped meanwhile (a real version superseded)
        return f"counted {row['counted']} of {sent} (the rest kept unseen, or dropped uncounted)"
    if row["logged"] < sent:
        return f"logged {row['logged']} of {sent}"
    return ""


def actor_stats(actor_id: str, env_step: int = 0) -> Any:
    # done: the learner grants no credits to it
    return examples.actor_stats(actor_id, env_step, target_env_steps=MARK, success_rate=0.0, done=True)


def learner_stats(learner_step: int) -> Any:
    return examples.learner_stats(learner_step, updates_per_s=0.0)
