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
  (:class:`GeneratorPolicy` through :class:`modec.acting.rollout.Rollout`): its inference is charged by the device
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
import secrets
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.envs import resolve_tasks
from modec.errors import ConfigError
from modec.files import read_json, write_json_atomic
from modec.runtime import configure_logging
from modec.settings import BudgetSpec, CommandSettings, ServiceSettings
from modec.sources import Loaded, record
from modec.wire.keys import check_chunk
from services.budget.settings import BudgetSettings
from services.clfd.runtime import DEMONSTRATOR, DRIVER, LEARNER
from services.clfd.settings import (
    ClfdDemonstratorSettings,
    ClfdDriverSettings,
    ClfdLearnerSettings,
    ClfdNetSettings,
    DriverTuning,
    StreamTasks,
)
from services.process import Child, free_ports, spawn, stop_children

log = logging.getLogger("modec.clfd")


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
            children.append(spawn(name, command, command.split(), settings, folder / "logs" / f"{name}.log"))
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
