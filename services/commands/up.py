"""``modec up``: the whole system on this machine, every service its own OS process.

Zenoh peers on loopback TCP with multicast off: each child listens on its own free port and
connects to the ports of the processes started before it, so the peers form a full mesh without
any external service. The run stops by itself after ``--steps`` env steps per actor, or on
Ctrl-C / SIGTERM; every child is reaped and the run folder gets summary.json and summary.md.
"""

from __future__ import annotations

import logging
import secrets
import signal
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from modec.emulation.chaos import ChaosEvent, backoff_s, parse_chaos
from modec.errors import ConfigError
from modec.files import read_json, write_json_atomic
from modec.imitation.config import Learning
from modec.reporting import summary as run_summary
from modec.reporting.progress import FleetProgress
from modec.runtime import configure_logging, open_telemetry
from modec.settings import (
    DEVICE_CHOICES,
    ConstraintSettings,
    DeviceName,
    ExperimentSettings,
    FleetModeSettings,
    LearningModeSettings,
    RunLengthSettings,
    RunSettings,
    TrainingEvalGroup,
    TrainingSettings,
)
from modec.sources import Loaded, record
from modec.wire.keys import Keys, check_chunk
from modec.wire.transport import Subscription, ZenohTransport, zenoh_config
from services.actor.evaluator import EvaluatorSettings
from services.actor.settings import ActorSettings, ActorTuning
from services.budget.settings import BudgetSettings, BudgetTuning
from services.learner.settings import LearnerSettings, LearnerTuning
from services.process import Child, free_ports, spawn, stop_children, wait_until

log = logging.getLogger("modec.up")


class ServiceTunings(BaseModel):
    """Settings only one service reads, under its name."""

    actor: ActorTuning = Field(default_factory=ActorTuning, description="settings of every actor")
    learner: LearnerTuning = Field(default_factory=LearnerTuning, description="settings of the learner")
    budget: BudgetTuning = Field(default_factory=BudgetTuning, description="settings of the budget service")


SERVICE_GROUPS: dict[str, type[BaseSettings]] = {
    "actor": ActorSettings,
    "learner": LearnerSettings,
    "budget": BudgetSettings,
}

EVALUATOR = "evaluator"  # the evaluator's actor id

# Settings each child gets from `modec up` itself, and why (refused if a user sets them).
WIRED = {
    "actor_id": "one actor per --devices entry, named <device>-<n>",
    "device": "set by --devices",
    "actor_index": "the actor's position in --devices",
    "n_actors": "the length of --devices",
    "zenoh": "every process gets its own loopback endpoint",
    "run_id": "set --run-id once at the top",
    "run_actors": "the actor ids of --devices",
    "run_learning": "set by --learning",
    "out": "set --out once at the top",
    "resume": "set --resume once at the top",
    "config": "give --config to modec up itself",
    "restart": "modec up counts the restarts of each process itself",
}


UP_OWN = frozenset({"run_id", "out", "resume", "config"})  # wired into the children from up's own


class UpSettings(
    ServiceTunings,
    TrainingEvalGroup,
    RunLengthSettings,
    FleetModeSettings,
    ConstraintSettings,
    TrainingSettings,
    LearningModeSettings,
    ExperimentSettings,
    RunSettings,
):
    """Run budget service, learner and one actor per device on this machine.

    Settings shared by the services are given once at the top; a setting only one service reads
    goes under its name (--actor.transition-batch 16, --learner.credit-chunk 256,
    --budget.stats-every-s 5). Ids and endpoints are wired by modec up itself.
    """

    model_config = SettingsConfigDict(env_prefix="MODEC_UP_")

    run_id: str = Field(default="", description="run id; empty means <date>-<time>-<random>")
    # The main job's defaults, chosen by measurement (README, "Learning modes"): DAgger from the
    # scripted experts on normalised inputs, training episodes cut at their first success,
    # 8,000 steps per actor. The services' own defaults stay the seed's protocol (SAC).
    learning: Learning = Field(
        default="dagger", description="dagger (the scripted experts label every step), sac (the seed's) or sac-bc"
    )
    obs_norm: bool = Field(
        default=True, description="normalise the state part of observations by running mean and std (--no-obs-norm)"
    )
    cut_after_success: int | None = Field(
        default=0, ge=0, description="cut a training episode this many steps after its first success (null: never)"
    )
    steps: int = Field(default=8000, ge=1, description="environment steps per actor, then stop")
    devices: list[DeviceName] = Field(
        default=["nano", "xavier", "orin"],
        description=f"one actor per entry: {DEVICE_CHOICES}",
    )
    resume: bool = Field(
        default=False, description="continue the run in --out (the learner resumes from its checkpoint)"
    )
    host: str = Field(default="127.0.0.1", description="loopback address the peers listen on")
    drain_timeout_s: float = Field(
        default=60.0,
        gt=0,
        description="how long the learner may take to receive the last transitions (the evaluator: its last report)",
    )
    chaos: str = Field(
        default="",
        description="faults to inject: kill:<process>@<seconds> or kill:<process>@<N>steps (an actor's own env "
        "steps, every actor's together for another process),... (SIGKILL learner, budget, evaluator or an actor)",
    )
    max_restarts: int = Field(
        default=5,
        ge=0,
        description="restarts allowed per process (after --restart-backoff-s, doubling to 10 s); then the run fails",
    )
    restart_backoff_s: float = Field(
        default=0.5,
        gt=0,
        le=600,
        description="wait before a process's first restart; each further restart of it waits twice as long, "
        "at most 10 s (or this, if longer)",
    )
    fork_server: bool = Field(
        default=True,
        description="start the services from one process that imported torch, Meta-World, Zenoh and Rerun once "
        "(each then starts in seconds, also when several start together); off: each is a fresh interpreter",
    )

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, value: str) -> str:
        return check_chunk(value, "run_id") if value else value

    @field_validator("host")
    @classmethod
    def _host(cls, value: str) -> str:
        try:
            socket.inet_aton(value)
        except OSError:
            raise ConfigError(f"--host {value!r} must be an IPv4 address, e.g. 127.0.0.1") from None
        return value

    @model_validator(mode="after")
    def _keys_name_actors(self) -> UpSettings:
        known = set(self.devices) | set(actor_ids(self.devices))
        for option, mapping in (("--budget-presets", self.budget_presets), ("--resample-by", self.resample_by)):
            for key in mapping:
                if key not in known:
                    raise ConfigError(
                        f"{option} key {key!r} is neither a device nor an actor id of this run: {sorted(known)}"
                    )
        return self

    @model_validator(mode="after")
    def _chaos_names_processes(self) -> UpSettings:
        parse_chaos(self.chaos, self.process_names())
        return self

    def process_names(self) -> list[str]:
        return ["budget", "learner", *actor_ids(self.devices), *([EVALUATOR] if self.eval.every > 0 else [])]

    def chaos_events(self) -> list[ChaosEvent]:
        return parse_chaos(self.chaos, self.process_names())

    @field_validator("devices")
    @classmethod
    def _devices(cls, value: list[str]) -> list[str]:
        if not value:
            raise ConfigError("--devices needs at least one device, e.g. nano,xavier,orin")
        return value

    @classmethod
    def refuse_keys(cls, data: dict, where: str) -> None:
        """Stop a setting that modec up wires itself, or a shared one given under a service."""
        for group, child in SERVICE_GROUPS.items():
            for key in data.get(group) or {}:
                name = key.replace("-", "_")
                flag = f"--{group}.{name.replace('_', '-')}"
                if name in WIRED:
                    raise ConfigError(f"{flag} ({where}) is wired by modec up itself: {WIRED[name]}")
                if name in cls.model_fields and name in child.model_fields:
                    raise ConfigError(
                        f"{flag} ({where}) is shared by the services: set --{name.replace('_', '-')} once at the top"
                    )
        for key in data:
            name = key.replace("-", "_")
            if "." in name:
                group, rest = name.split(".", 1)
                cls.refuse_keys({group: {rest: None}}, where)
            elif name in WIRED and name not in UP_OWN:
                raise ConfigError(f"--{key} ({where}) is wired by modec up itself: {WIRED[name]}")


FINISHED = "finished"
"""``summary.json``'s ``status`` of a run that did all its steps."""


def run_finished(folder: Path) -> bool:
    """Whether ``folder`` holds a run that finished (a stopped, failed or unreadable one did not)."""
    summary = folder / "summary.json"
    try:
        return summary.is_file() and read_json(summary).get("status") == FINISHED
    except (OSError, ValueError):
        return False


def actor_ids(devices: list[str]) -> list[str]:
    """One id per device entry: ``<device>-<n>``, n counting per device."""
    seen: Counter[str] = Counter()
    ids = []
    for device in devices:
        ids.append(f"{device}-{seen[device]}")
        seen[device] += 1
    return ids


def liveliness_of(keys: Keys, name: str, role: str) -> str:
    """The liveliness token a process of ``role`` named ``name`` declares once it serves."""
    if role in ("actor", "evaluator"):
        return keys.alive(role, name)
    return keys.alive(role, "main")


class Fleet:
    """Starts, watches, restarts and stops the child processes of one run.

    A child that exits with an error is restarted after a back-off, at most ``--max-restarts``
    times: an actor as a new incarnation (a new stream to the learner) for the steps it has
    left, the learner from its checkpoint and replay log. A restarted peer connects to every
    other process's endpoint itself, so the mesh is whole again whoever it had connected to.
    """

    def __init__(self, s: UpSettings) -> None:
        self.s = s
        self.run_id = s.run_id or f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
        self.folder = s.out if s.out is not None else Path("runs") / self.run_id
        self.children: list[Child] = []  # every process started, the restarted ones' earlier ones too
        self.current: dict[str, Child] = {}  # the latest process under each name
        self.planned: dict[str, tuple[str, BaseSettings]] = {}
        self.endpoints: dict[str, str] = {}
        self.all_endpoints: list[str] = []
        self.restarts: Counter[str] = Counter()
        self.pending: dict[str, float] = {}  # name -> when it is restarted (monotonic)
        self.stop = threading.Event()
        self.actor_ids = actor_ids(s.devices)

    def child_settings(self, cls: type[BaseSettings], group: str, **wired: object) -> BaseSettings:
        """A child's settings: the shared ones from the top, its own group, and what up wires."""
        s = self.s
        shared = {
            name: getattr(s, name)
            for name in cls.model_fields
            if name in type(s).model_fields and name not in WIRED and name not in SERVICE_GROUPS
        }
        wired = {
            "run_id": self.run_id,
            "out": self.folder,
            "run_actors": self.actor_ids,
            "run_learning": s.learning,
            **wired,
        }
        return cls(**{**shared, **getattr(s, group).model_dump(), **wired})  # what up wires wins

    def _spawn(self, name: str, role: str, settings: BaseSettings, restart: int = 0) -> None:
        log_path = self.folder / "logs" / (f"{name}.r{restart}.log" if restart else f"{name}.log")
        child = spawn(name, role, [role], settings, log_path, restart, fork=self.s.fork_server)
        self.children.append(child)
        self.current[name] = child

    def plan(self, endpoints: list[str]) -> list[tuple[str, str, BaseSettings]]:
        """(name, role, settings) of every child, in start order, each validated here first."""
        self.all_endpoints = list(endpoints)

        def zenoh(index: int) -> dict:
            return {"mode": "peer", "listen": [endpoints[index]], "connect": endpoints[:index]}

        evaluating = self.s.eval.every > 0
        # the evaluator's constraints come from the budget service like everyone's, under its own id
        budget_specs = {**self.s.budget_presets, **({EVALUATOR: self.s.eval.constraint} if evaluating else {})}
        children: list[tuple[str, str, BaseSettings]] = [
            (
                "budget",
                "budget",
                self.child_settings(BudgetSettings, "budget", zenoh=zenoh(1), budget_presets=budget_specs),
            ),
            (
                "learner",
                "learner",
                self.child_settings(LearnerSettings, "learner", zenoh=zenoh(2), resume=self.s.resume),
            ),
        ]
        for i, (actor_id, device) in enumerate(zip(self.actor_ids, self.s.devices, strict=True)):
            settings = self.child_settings(
                ActorSettings,
                "actor",
                zenoh=zenoh(3 + i),
                actor_id=actor_id,
                device=device,
                actor_index=i,
                n_actors=len(self.s.devices),
            )
            children.append((actor_id, "actor", settings))
        if evaluating:
            evaluator = self.child_settings(
                EvaluatorSettings,
                "actor",
                zenoh=zenoh(3 + len(self.actor_ids)),
                actor_id=EVALUATOR,
                device=self.s.eval.device,
                actor_index=0,
                n_actors=1,
                flow_control=False,
            )
            children.append((EVALUATOR, "evaluator", evaluator))
        for name, _role, settings in children:
            self.endpoints[name] = settings.zenoh.listen[0]
        return children

    def start(self, children: list[tuple[str, str, BaseSettings]]) -> None:
        (self.folder / "logs").mkdir(parents=True, exist_ok=True)
        for name, role, settings in children:
            self.planned[name] = (role, settings)
            self._spawn(name, role, settings)

    # ---------------------------------------------------------------- faults and restarts
    def kill(self, name: str) -> int | None:
        """SIGKILL the process running under ``name``; its pid, or None if none is running."""
        child = self.current.get(name)
        if child is None or child.process.poll() is not None:
            return None
        child.process.kill()
        return child.process.pid

    def steps_done(self, actor_id: str) -> int:
        """Env steps the earlier processes of ``actor_id`` took, from their parts (rewritten every 2 s)."""
        parts = self.folder / "parts"
        names = [f"actor-{actor_id}.json", *(f"actor-{actor_id}.r{k}.json" for k in range(1, self.restarts[actor_id]))]
        done = 0
        for name in names:
            part = read_json(parts / name)
            if isinstance(part, dict):
                done += int(part.get("env_steps", 0))
        return done

    def restart_settings(self, name: str) -> BaseSettings:
        role, settings = self.planned[name]
        own = self.endpoints[name]
        zenoh = settings.zenoh.model_copy(update={"connect": [e for e in self.all_endpoints if e != own]})
        update: dict = {"restart": self.restarts[name], "zenoh": zenoh}
        if role == "learner":
            update["resume"] = True  # from its checkpoint and replay log
        if role == "actor":
            update["steps"] = max(1, settings.steps - self.steps_done(name))
        return settings.model_copy(update=update)

    def watch(self, now: float) -> Child | None:
        """Schedule a restart for every child that failed, start the ones due; the child that
        failed past ``--max-restarts``, if any."""
        for name, child in self.current.items():
            code = child.process.poll()
            if code in (None, 0) or name in self.pending:
                continue
            if self.restarts[name] >= self.s.max_restarts:
                return child
            self.restarts[name] += 1
            delay = backoff_s(self.restarts[name], self.s.restart_backoff_s)
            self.pending[name] = now + delay
            print(
                f"\nmodec up: {name} exited with code {code}; restart {self.restarts[name]} of "
                f"{self.s.max_restarts} in {delay:.1f} s",
                file=sys.stderr,
                flush=True,
            )
        for name, due in list(self.pending.items()):
            if now >= due:
                del self.pending[name]
                self._spawn(name, self.planned[name][0], self.restart_settings(name), self.restarts[name])
        return None

    def actors_finished(self) -> bool:
        return not any(n in self.pending for n in self.actor_ids) and all(
            self.current[n].process.poll() == 0 for n in self.actor_ids
        )

    def terminate(self, roles: set[str], timeout: float = 60.0) -> None:
        stop_children([c for c in self.children if c.role in roles], timeout)

    def close(self) -> None:
        self.pending.clear()
        self.terminate({"actor", "evaluator", "learner", "budget"})
        for child in self.children:
            child.log_file.close()


class Recovery:
    """How long each process killed by --chaos took to serve again (its liveliness token back),
    and what the fleet's collection did meanwhile: when it grew again after the process was back
    (``collecting_again_after_s``, from the kill) and its longest stall in the two minutes after
    the kill (``collection_stalled_max_s``; the actors' steps as their stats report them, each second)."""

    WINDOW_S = 120.0

    def __init__(self, fleet: Fleet, transport: ZenohTransport, keys: Keys) -> None:
        self.fleet, self.transport, self.keys = fleet, transport, keys
        self.events: list[dict] = []
        self._checked_at = 0.0

    def killed(self, event: ChaosEvent, pid: int | None, at_s: float, env_steps: int) -> None:
        """``event`` fired ``at_s`` into the run, the actors having taken ``env_steps`` together."""
        self.events.append(
            {
                "event": str(event),
                "target": event.target,
                "at_s": round(at_s, 2),
                "env_steps": env_steps,
                "pid": pid,
                "killed": pid is not None,
            }
        )
        now = time.monotonic()
        self.events[-1].update({"_at": now, "_steps": env_steps, "_grew_at": now, "_stall": 0.0})

    def check(self, steps: int | None = None) -> None:
        """Look again (at most twice a second); ``steps``: the fleet's env steps now."""
        now = time.monotonic()
        if now - self._checked_at < 0.5:
            return
        self._checked_at = now
        for event in self.events:
            if steps is not None and event["killed"] and now - event["_at"] <= self.WINDOW_S:
                if steps > event["_steps"]:
                    if "recovered_after_s" in event and "collecting_again_after_s" not in event:
                        event["collecting_again_after_s"] = round(now - event["_at"], 2)
                    event["_steps"], event["_grew_at"] = steps, now
                event["_stall"] = max(event["_stall"], now - event["_grew_at"])
                event["collection_stalled_max_s"] = round(event["_stall"], 1)
            if not event["killed"] or "recovered_after_s" in event:
                continue
            child = self.fleet.current[event["target"]]
            if child.started_at <= event["_at"] or child.process.poll() is not None:
                continue  # not restarted yet
            token = liveliness_of(self.keys, child.name, child.role)
            if self.transport.alive(token, timeout=0.2):
                event["recovered_after_s"] = round(now - event["_at"], 2)

    def report(self) -> list[dict]:
        return [{k: v for k, v in e.items() if not k.startswith("_")} for e in self.events]


SESSION_FILES = ("parts", "logs", "rerun", "summary.json", "summary.md", "settings.json")


def archive_session(folder: Path) -> Path:
    """Move the previous session's outputs to ``folder/sessions/<n>/`` (the checkpoint stays)."""
    sessions = folder / "sessions"
    target = sessions / str(len(list(sessions.glob("*"))) if sessions.exists() else 0)
    target.mkdir(parents=True)
    for name in SESSION_FILES:
        if (folder / name).exists():
            (folder / name).rename(target / name)
    return target


def _drained(progress: FleetProgress, actor_sub: Subscription, learner_sub: Subscription, since: float) -> bool:
    """True once the learner, in stats sent after ``since`` (when the actors had finished: each
    waits until the learner has persisted all it sent), has done its due updates."""
    progress.take(actor_sub.drain(), learner_sub.drain())
    learner = progress.learner
    return learner is not None and progress.learner_at > since and learner.updates >= learner.updates_due


def run_up(s: UpSettings, sources: Mapping[str, str] | None = None) -> int:
    """Run the whole system; return the exit code. ``sources``: where each setting came from."""
    configure_logging(s.log_level)
    fleet = Fleet(s)
    ports = free_ports(s.host, 4 + len(s.devices))
    endpoints = [f"tcp/{s.host}:{p}" for p in ports]
    children = fleet.plan(endpoints)  # every child's settings validated before anything starts
    if (fleet.folder / "parts").exists() and not s.resume:
        raise ConfigError(
            f"{fleet.folder} already holds a run; choose another --out / --run-id, or pass --resume to continue it"
        )
    if s.resume and (fleet.folder / "parts").exists():
        archive_session(fleet.folder)
    fleet.folder.mkdir(parents=True, exist_ok=True)
    settings_record = record("up", Loaded(s, sources or {}))
    settings_record["processes"] = {name: record(role, Loaded(c))["settings"] for name, role, c in children}
    write_json_atomic(fleet.folder / "settings.json", settings_record)
    signal.signal(signal.SIGINT, lambda *_: fleet.stop.set())
    signal.signal(signal.SIGTERM, lambda *_: fleet.stop.set())
    keys = Keys(fleet.run_id)
    # up's own file carries the same blueprint as every child's
    settings_for_telemetry = s.model_copy(
        update={"run_id": fleet.run_id, "out": fleet.folder, "run_actors": fleet.actor_ids, "run_learning": s.learning}
    )
    telemetry = open_telemetry(settings_for_telemetry, "up", "main")
    print(
        f"modec up: run {fleet.run_id} -> {fleet.folder} ({len(s.devices)} actors x {s.steps} steps)",
        flush=True,
    )
    started = time.monotonic()
    code, reason = 0, FINISHED
    progress = FleetProgress(fleet.actor_ids)
    interactive = sys.stdout.isatty()
    chaos = s.chaos_events()
    with ZenohTransport(zenoh_config("peer", listen=[endpoints[0]])) as transport:
        actor_sub = transport.subscribe(keys.actor_stats_all())
        learner_sub = transport.subscribe(keys.learner_stats())
        recovery = Recovery(fleet, transport, keys)
        fleet.start(children)
        last_print = 0.0
        try:
            while not fleet.stop.wait(0.25):
                progress.take(actor_sub.drain(), learner_sub.drain())
                now = time.monotonic()
                if now - last_print >= (1.0 if interactive else 10.0):
                    line = progress.line(now - started)
                    if fleet.restarts:
                        line += " | restarts " + ", ".join(f"{n} {k}" for n, k in sorted(fleet.restarts.items()))
                    print(
                        ("\r" + line + "\033[K") if interactive else line,
                        end="" if interactive else "\n",
                        flush=True,
                    )
                    last_print = now
                for event in [e for e in chaos if progress.due(e, now - started)]:
                    chaos.remove(event)
                    pid = fleet.kill(event.target)
                    recovery.killed(event, pid, now - started, progress.steps())
                    print(f"\nmodec up: chaos: {event} (pid {pid})", file=sys.stderr, flush=True)
                failed = fleet.watch(now)
                if failed is not None:
                    code = 1
                    reason = (
                        f"{failed.name} exited with code {failed.process.returncode} "
                        f"after {fleet.restarts[failed.name]} restarts (--max-restarts {s.max_restarts})"
                    )
                    print(
                        f"\nmodec up: {reason}; last lines of {failed.log_path}:\n{failed.tail()}",
                        file=sys.stderr,
                    )
                    break
                recovery.check(progress.steps())
                if fleet.actors_finished():
                    break
            else:
                code, reason = 130, "interrupted"
            # actors first (each waits until the learner has its last batches), then the learner's due
            # updates, then (a finished run) the evaluation of the last env steps
            actors_done_at = time.monotonic()
            fleet.terminate({"actor"})
            if code != 1:  # after a failure nobody may be left to drain

                def drained() -> bool:
                    recovery.check(progress.steps())  # a process restarted late is still timed
                    return _drained(progress, actor_sub, learner_sub, actors_done_at)

                def drained_and_evaluated() -> bool:
                    return drained() and not progress.learner.evaluation_waiting

                wait_until(drained, s.drain_timeout_s)
                if code == 0 and s.eval.every > 0 and not wait_until(drained_and_evaluated, s.drain_timeout_s):
                    log.warning(
                        "the last evaluation did not report within %.0f s (--drain-timeout-s): the curve stops short",
                        s.drain_timeout_s,
                    )
            fleet.terminate({"evaluator"})
        finally:
            if interactive:
                print()
            unrestarted = set(fleet.pending)  # killed, its restart not due before the run ended
            fleet.close()
            actor_sub.close()
            learner_sub.close()
            telemetry.close()
    failed_late = [
        c for c in fleet.current.values() if c.process.returncode not in (0, None) and c.name not in unrestarted
    ]
    if code == 0 and failed_late:  # e.g. the learner failed writing its last checkpoint
        child = failed_late[0]
        code, reason = 1, f"{child.name} exited with code {child.process.returncode}"
        print(f"modec up: {reason}; last lines of {child.log_path}:\n{child.tail()}", file=sys.stderr)
    summary = run_summary.collect(
        fleet.folder,
        fleet.run_id,
        {
            "status": reason,
            "wall_s": round(time.monotonic() - started, 2),
            "exit_codes": {c.name: c.process.returncode for c in fleet.current.values()},
            "restarts": {name: fleet.restarts[name] for name in fleet.planned},
            "exit_codes_by_process": [
                {"name": c.name, "restart": c.restart, "pid": c.process.pid, "code": c.process.returncode}
                for c in fleet.children
            ],
            "chaos": recovery.report(),
        },
    )
    run_summary.write(fleet.folder, summary)
    print(run_summary.markdown(summary))
    print(
        f"results: {fleet.folder / 'summary.json'}, {fleet.folder / 'summary.md'}; "
        f"Rerun: rerun {fleet.folder / 'rerun'}/*.rrd"
    )
    return code
