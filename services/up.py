"""``modec up``: the whole system on this machine, every service its own OS process.

Zenoh peers on loopback TCP with multicast off: each child listens on its own free port and
connects to the ports of the processes started before it, so the peers form a full mesh without
any external service. The run stops by itself after ``--steps`` env steps per actor, or on
Ctrl-C / SIGTERM; every child is reaped and the run folder gets summary.json and summary.md.
"""

from __future__ import annotations

import ctypes
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from modec import summary as run_summary
from modec.errors import ConfigError
from modec.files import write_json_atomic
from modec.keys import Keys, check_chunk
from modec.runtime import configure_logging, open_telemetry
from modec.settings import (
    DEVICE_CHOICES,
    CommandSettings,
    ConstraintSettings,
    DeviceName,
    ExperimentSettings,
    FleetModeSettings,
    RunLengthSettings,
    RunSettings,
    TrainingEvalGroup,
    TrainingSettings,
)
from modec.sources import Loaded, record, to_argv
from modec.transport import Sample, Subscription, ZenohTransport, zenoh_config
from modec.wire.codec import decode_or_none
from modec.wire.models import ActorStats, LearnerStats
from services.actor.evaluate import EvaluatorSettings
from services.actor.settings import ActorSettings, ActorTuning
from services.budget.settings import BudgetSettings, BudgetTuning
from services.learner.settings import LearnerSettings, LearnerTuning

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
    "out": "set --out once at the top",
    "resume": "set --resume once at the top",
    "config": "give --config to modec up itself",
}


UP_OWN = frozenset({"run_id", "out", "resume", "config"})  # wired into the children from up's own


class UpSettings(
    ServiceTunings,
    TrainingEvalGroup,
    RunLengthSettings,
    FleetModeSettings,
    ConstraintSettings,
    TrainingSettings,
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
        description="how long the learner may take to receive the last transitions",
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


def actor_ids(devices: list[str]) -> list[str]:
    """One id per device entry: ``<device>-<n>``, n counting per device."""
    seen: Counter[str] = Counter()
    ids = []
    for device in devices:
        ids.append(f"{device}-{seen[device]}")
        seen[device] += 1
    return ids


def free_ports(host: str, n: int) -> list[int]:
    """``n`` distinct TCP ports free on ``host`` right now."""
    sockets = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            sockets.append(s)
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it


def _die_with_parent() -> None:  # runs in the child before exec: no orphans if `modec up` dies
    _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    name: str
    role: str
    process: subprocess.Popen
    log_path: Path
    log_file: IO[str]

    def tail(self, lines: int = 20) -> str:
        if not self.log_file.closed:
            self.log_file.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


def child_environment() -> dict[str, str]:
    """This process's environment, with the roots of the code it runs first on PYTHONPATH.

    A child then imports the same checkout as `modec up` itself, whichever checkout an
    editable install happens to point at.
    """
    import modec
    import services

    roots = [str(Path(p.__file__).resolve().parents[1]) for p in (modec, services)]
    inherited = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys([*roots, *inherited]))}


class Fleet:
    """Starts, watches and stops the child processes of one run."""

    def __init__(self, s: UpSettings) -> None:
        self.s = s
        self.run_id = s.run_id or f"{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"
        self.folder = s.out if s.out is not None else Path("runs") / self.run_id
        self.children: list[Child] = []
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
        wired = {"run_id": self.run_id, "out": self.folder, "run_actors": self.actor_ids, **wired}
        return cls(**{**shared, **getattr(s, group).model_dump(), **wired})  # what up wires wins

    def _spawn(self, name: str, role: str, args: list[str]) -> None:
        log_path = self.folder / "logs" / f"{name}.log"
        log_file = log_path.open("w")
        command = [sys.executable, "-m", "services.cli", role, *args]
        process = subprocess.Popen(
            command,
            env=child_environment(),
            stdout=log_file,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        self.children.append(Child(name, role, process, log_path, log_file))

    def plan(self, endpoints: list[str]) -> list[tuple[str, str, BaseSettings]]:
        """(name, role, settings) of every child, in start order, each validated here first."""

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
        return children

    def start(self, children: list[tuple[str, str, BaseSettings]]) -> None:
        (self.folder / "logs").mkdir(parents=True, exist_ok=True)
        for name, role, settings in children:
            self._spawn(name, role, to_argv(settings))

    def terminate(self, roles: set[str], timeout: float = 60.0) -> None:
        targets = [c for c in self.children if c.role in roles and c.process.poll() is None]
        for child in targets:
            child.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for child in targets:
            try:
                child.process.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop within %.0f s; killing it", child.name, timeout)
                child.process.kill()
                child.process.wait()

    def close(self) -> None:
        self.terminate({"actor", "evaluator", "learner", "budget"})
        for child in self.children:
            child.log_file.close()


class Progress:
    """Latest stats of every actor and of the learner, as one line."""

    def __init__(self, actor_ids: list[str]) -> None:
        self.actors: dict[str, ActorStats] = {}
        self.learner: LearnerStats | None = None
        self.actor_ids = actor_ids

    def take(self, samples_actor: list[Sample], samples_learner: list[Sample]) -> None:
        for sample in samples_actor:
            if (st := decode_or_none(sample.payload, ActorStats, sample.key)) is not None:
                self.actors[st.actor_id] = st
        for sample in samples_learner:
            if (ln := decode_or_none(sample.payload, LearnerStats, sample.key)) is not None:
                self.learner = ln

    def line(self, elapsed: float) -> str:
        parts = [f"[{elapsed:6.0f}s]"]
        for actor_id in self.actor_ids:
            st = self.actors.get(actor_id)
            if st is None:
                parts.append(f"{actor_id} starting")
            else:
                miss = st.deadline_misses / st.env_step if st.env_step else 0.0
                parts.append(f"{actor_id} {st.env_step}/{st.target_env_steps} miss {miss:.0%}")
        if self.learner:
            ln = self.learner
            parts.append(f"learner {ln.updates} upd ({ln.updates_per_s:.0f}/s) v{ln.policy_version}")
            if ln.phase:
                parts.append(ln.phase)
        return " | ".join(parts)

    def sent_total(self) -> int | None:
        """Transitions all actors sent, once every actor has reported done."""
        if len(self.actors) < len(self.actor_ids) or not all(a.done for a in self.actors.values()):
            return None
        return sum(a.transitions_sent for a in self.actors.values())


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


def wait_until(predicate: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


def _drained(progress: Progress, actor_sub: Subscription, learner_sub: Subscription) -> bool:
    """True once the learner reports every transition the finished actors sent, and its due updates."""
    progress.take(actor_sub.drain(), learner_sub.drain())
    sent, learner = progress.sent_total(), progress.learner
    return (
        sent is not None
        and learner is not None
        and learner.transitions_received_session >= sent
        and learner.updates >= learner.updates_due
    )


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
        update={"run_id": fleet.run_id, "out": fleet.folder, "run_actors": fleet.actor_ids}
    )
    telemetry = open_telemetry(settings_for_telemetry, "up", "main")
    print(
        f"modec up: run {fleet.run_id} -> {fleet.folder} ({len(s.devices)} actors x {s.steps} steps)",
        flush=True,
    )
    started = time.monotonic()
    code, reason = 0, "finished"
    progress = Progress(fleet.actor_ids)
    interactive = sys.stdout.isatty()
    with ZenohTransport(zenoh_config("peer", listen=[endpoints[0]])) as transport:
        actor_sub = transport.subscribe(keys.actor_stats_all())
        learner_sub = transport.subscribe(keys.learner_stats())
        fleet.start(children)
        last_print = 0.0
        try:
            while not fleet.stop.wait(0.25):
                progress.take(actor_sub.drain(), learner_sub.drain())
                now = time.monotonic()
                if now - last_print >= (1.0 if interactive else 10.0):
                    line = progress.line(now - started)
                    print(
                        ("\r" + line + "\033[K") if interactive else line,
                        end="" if interactive else "\n",
                        flush=True,
                    )
                    last_print = now
                failed = [c for c in fleet.children if c.process.poll() not in (None, 0)]
                if failed:
                    child = failed[0]
                    code, reason = 1, f"{child.name} exited with code {child.process.returncode}"
                    print(
                        f"\nmodec up: {reason}; last lines of {child.log_path}:\n{child.tail()}",
                        file=sys.stderr,
                    )
                    break
                if all(c.process.poll() == 0 for c in fleet.children if c.role == "actor"):
                    break
            else:
                code, reason = 130, "interrupted"
            # actors first (each flushes its last batch), then let the learner receive everything
            fleet.terminate({"actor", "evaluator"})
            if code != 1:  # after a failure nobody may be left to drain
                wait_until(lambda: _drained(progress, actor_sub, learner_sub), s.drain_timeout_s)
        finally:
            if interactive:
                print()
            fleet.close()
            actor_sub.close()
            learner_sub.close()
            telemetry.close()
    failed_late = [c for c in fleet.children if c.process.returncode not in (0, None)]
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
            "exit_codes": {c.name: c.process.returncode for c in fleet.children},
        },
    )
    run_summary.write(fleet.folder, summary)
    print(run_summary.markdown(summary))
    print(
        f"results: {fleet.folder / 'summary.json'}, {fleet.folder / 'summary.md'}; "
        f"Rerun: rerun {fleet.folder / 'rerun'}/*.rrd"
    )
    return code


class SummarizeSettings(CommandSettings):
    """Merge the per-process parts of a run folder into summary.json and summary.md."""

    model_config = SettingsConfigDict(env_prefix="MODEC_SUMMARIZE_")

    out: Path = Field(description="the run folder (it holds parts/ from each process)")
    run_id: str = Field(default="", description="run id to record; empty means the folder's name")


def run_summarize(s: SummarizeSettings) -> int:
    """For runs started service by service (compose, several hosts): no `modec up` merged them."""
    if not (s.out / "parts").is_dir():
        raise ConfigError(f"{s.out} has no parts/ folder: is it a run folder (--out of the services)?")
    summary = run_summary.collect(s.out, s.run_id or s.out.name)
    run_summary.write(s.out, summary)
    print(run_summary.markdown(summary))
    return 0
