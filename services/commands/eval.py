"""``modec eval RUN...``: every run's checkpoint on a grid of devices x constraints x seeds.

This process loads each run's checkpoint (its learner's own settings say which policy, tasks,
network and seed; its actors' say the episode length), serves the acting weights and the cells'
constraint streams over Zenoh, and starts one evaluation actor process per run and device, as
training does (``services.actor.evaluator``): each cell runs ``--goals`` goals of every task,
drawn by the run's seed and the cell's evaluation seed. Then it writes eval.json, eval.md and the
plots (``modec.evaluation.report``).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Literal

import safetensors.torch
from pydantic import Field
from pydantic_settings import CliPositionalArg, SettingsConfigDict

from modec.envs import META_WORLD_MAX_STEPS, N_VARIATIONS, resolve_tasks
from modec.errors import ConfigError, ModecError
from modec.evaluation import grid as evaluation
from modec.evaluation import report
from modec.learning.checkpoint import load_checkpoint, unflatten_state
from modec.policies import EnvSpec, get_builder
from modec.reporting.telemetry import RecordingTelemetry
from modec.runtime import configure_logging
from modec.settings import CommandSettings, DeviceName, TaskSet, check_budget_spec, check_device
from modec.wire.codec import encode
from modec.wire.keys import Keys
from modec.wire.models import Weights
from modec.wire.transport import ZenohTransport, zenoh_config
from modec.wire.weights import policy_state_bytes
from services.actor.evaluator import EvalActorSettings, EvalCell
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.learner.settings import LearnerSettings
from services.process import free_ports, spawn

log = logging.getLogger("modec.eval")


class EvalSettings(CommandSettings):
    """Evaluate trained runs on a grid of devices x constraint specs x seeds (no learning)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_EVAL_")

    runs: CliPositionalArg[list[str]] = Field(description="run folders to evaluate (each holds learner/)")
    devices: list[DeviceName] = Field(default=[], description="devices; empty means the default grid's")
    constraints: list[str] = Field(
        default=[],
        description=(
            "budget specs for every device, e.g. fixed:8,orin-12-2, or DEVICE@SPEC for one device, e.g. "
            "orin@fixed:8,xavier@xavier-15-4; empty means the default grid"
        ),
    )
    tasks: TaskSet | None = Field(
        default=None, description="tasks to evaluate on (some of each run's); none means all of the run's"
    )
    goals: int = Field(
        default=10,
        ge=1,
        le=N_VARIATIONS,
        description=(
            "goals per task in every cell and seed: distinct ones of Meta-World's 50 variations, drawn by the "
            "run's seed and the evaluation seed (goals x tasks episodes; an episode stops at its first success)"
        ),
    )
    seeds: int = Field(
        default=1,
        ge=1,
        description=(
            "evaluation seeds per cell, each with its own goals; 1 by default, since --goals 10 already gives "
            "every task 10 goals in every cell (more seeds: more goals, in separate draws)"
        ),
    )
    episodes: int | None = Field(
        default=None, description="removed: a cell runs --goals N goals of every task (N x tasks episodes)"
    )
    max_episode_steps: int | None = Field(
        default=None, ge=1, le=META_WORLD_MAX_STEPS, description="episode length; none: the run's own (its actors')"
    )
    checkpoint: Literal["last", "best"] = Field(default="last", description="which checkpoint of each run")
    out: Path = Field(default=Path("runs/eval"), description="folder for eval.json, eval.md and the plots")
    parallel: int = Field(default=2, ge=1, description="evaluation actor processes at a time")
    host: str = Field(default="127.0.0.1", description="loopback address the peers listen on")
    seed: int = Field(default=0, ge=0, description="seed of the constraint streams")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")

    def model_post_init(self, _context: object) -> None:
        if self.episodes is not None:
            raise ConfigError(
                "--episodes is gone: every cell runs --goals N goals of every task (N x tasks episodes per seed; "
                "10 by default); give --goals instead"
            )
        for entry in self.constraints:
            device, spec = evaluation.split_constraint(entry)
            try:
                if device is not None:
                    check_device(device)
                check_budget_spec(spec)
            except ConfigError as error:
                raise ConfigError(f"--constraints {entry}: {error}") from None
            if device is not None and self.devices and device not in self.devices:
                raise ConfigError(f"--constraints {entry}: {device} is not among --devices {self.devices}")


def learner_settings(run: Path) -> LearnerSettings:
    """What the run's learner was started with (its settings record)."""
    path = run / "settings" / "learner-main.json"
    if not path.exists():
        raise ConfigError(f"{run} has no {path.relative_to(run)}: is it a run folder written by modec up?")
    recorded = json.loads(path.read_text())["settings"]
    # only the run's own policy's settings: another policy's may have changed since (its fields are not this run's)
    policy = str(recorded.get("policy", "static"))
    keep = {"policy", "tasks", "obs", "obs_norm", "net", "sac_preset", "sac", "seed", policy, f"{policy}_preset"}
    return LearnerSettings(**{k: v for k, v in recorded.items() if k in keep})


def episode_steps(run: Path) -> int:
    """The episode length the run's actors had (``settings/actor-*.json``); ConfigError if they differ or
    the run recorded none."""
    lengths = {}
    for path in sorted((run / "settings").glob("actor-*.json")):
        lengths[path.name] = json.loads(path.read_text())["settings"].get("max_episode_steps", META_WORLD_MAX_STEPS)
    if not lengths:
        raise ConfigError(
            f"{run} has no settings/actor-*.json to read its episode length from: give --max-episode-steps"
        )
    if len(set(lengths.values())) > 1:
        raise ConfigError(f"{run}'s actors had different episode lengths {lengths}: give --max-episode-steps")
    return int(next(iter(lengths.values())))


def acting_weights(run: Path, which: str) -> tuple[LearnerSettings, bytes, int]:
    """The run's learner settings, the acting network's weights from its checkpoint, and their version."""
    settings = learner_settings(run)
    folder = run / "learner" if which == "last" else run / "learner" / "best"
    loaded = load_checkpoint(folder)
    if loaded is None:
        raise ConfigError(f"{folder} holds no checkpoint ({which}); train the run first or choose --checkpoint last")
    tensors, meta = loaded
    if meta.get("kind") == "acting":  # learner/best: the evaluated acting network alone
        return settings, safetensors.torch.save(tensors), int(meta["version"])
    builder = get_builder(settings.policy).configure(settings)
    env = EnvSpec.of_settings(settings)
    learner = builder.build_learner(env, settings.net, settings.sac, settings.seed)
    learner.load_state_dict(unflatten_state(tensors, meta["learner"]))
    return settings, policy_state_bytes(learner.network), int(meta["version"])


def run_eval(s: EvalSettings) -> int:
    configure_logging(s.log_level)
    runs = [Path(r) for r in s.runs]
    loaded = [acting_weights(run, s.checkpoint) for run in runs]  # fail fast, before any process starts
    lengths = [s.max_episode_steps or episode_steps(run) for run in runs]
    names = [run.name or str(run) for run in runs]
    if len(set(names)) != len(names):
        raise ConfigError(f"runs {names} share a folder name: give runs with distinct names")
    s.out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    endpoint = f"tcp/{s.host}:{free_ports(s.host, 1)[0]}"
    stop = threading.Event()
    jobs: list[tuple[str, EvalActorSettings]] = []
    with ZenohTransport(zenoh_config("peer", listen=[endpoint])) as transport:
        budgets = []
        for index, (settings, tensors, version) in enumerate(loaded):
            keys = Keys(f"eval-{index}")
            weights = encode(
                Weights(
                    learner_started_at=started,
                    version=version,
                    learner_step=0,
                    policy=settings.policy,
                    published_at=started,
                    tensors=tensors,
                )
            )
            transport.serve(keys.weights(), lambda _k, _p, payload=weights: payload)
            run_tasks = resolve_tasks(settings.tasks)
            visit = list(resolve_tasks(s.tasks)) if s.tasks else []
            if any(t not in run_tasks for t in visit):
                raise ConfigError(f"--tasks {s.tasks}: run {names[index]} was trained on {list(run_tasks)}")
            cells = evaluation.grid(s.devices, s.constraints, s.seeds, pixels=settings.obs == "pixels")
            streams = {cell.actor_id(i): cell for i, cell in enumerate(cells)}
            budget = BudgetService(
                BudgetSettings(
                    run_id=keys.run_id, seed=s.seed, budget_presets={k: c.constraint for k, c in streams.items()}
                ),
                transport,
                RecordingTelemetry(),
            )
            thread = threading.Thread(target=budget.run, args=(stop,), daemon=True)
            thread.start()
            budgets.append(thread)
            for device in dict.fromkeys(c.device for c in cells):
                actor = EvalActorSettings(
                    run_id=keys.run_id,
                    out=s.out / "runs" / f"{index}-{names[index]}",
                    rerun=False,
                    log_level=s.log_level,
                    policy=settings.policy,
                    tasks=settings.tasks,
                    obs=settings.obs,
                    obs_norm=settings.obs_norm,
                    encoder=settings.encoder,
                    visit=visit,
                    net=settings.net,
                    **settings.policy_settings(),
                    actor_id=device,
                    device=device,
                    seed=settings.seed,  # the run's: its goals are drawn by it
                    goals=s.goals,
                    max_episode_steps=lengths[index],
                    cells=[
                        EvalCell(stream=k, constraint=c.constraint, seed=c.seed)
                        for k, c in streams.items()
                        if c.device == device
                    ],
                    zenoh={"mode": "peer", "connect": [endpoint]},
                )
                jobs.append((f"{index}-{device}", actor))
        try:
            _run_jobs(jobs, s.out / "logs", s.parallel)
        finally:
            stop.set()
            for thread in budgets:
                thread.join(10)
    rows = []
    for index, (settings, _, _) in enumerate(loaded):
        records = []
        for part in sorted((s.out / "runs" / f"{index}-{names[index]}" / "parts").glob("actor-*.json")):
            records += json.loads(part.read_text())["cells"]
        rows += report.aggregate(names[index], settings.policy, records)
    meta = {
        "runs": [str(r) for r in runs],
        "run_seeds": {names[i]: settings.seed for i, (settings, _, _) in enumerate(loaded)},
        "checkpoint": s.checkpoint,
        "seeds": s.seeds,
        "goals": s.goals,
        "max_episode_steps": dict(zip(names, lengths, strict=True)),
        "wall_s": round(time.time() - started, 1),
    }
    written = report.write(s.out, rows, meta)
    print((s.out / "eval.md").read_text())
    print("written: " + ", ".join(str(p) for p in written))
    return 0


def _run_jobs(jobs: list[tuple[str, EvalActorSettings]], logs: Path, parallel: int) -> None:
    """Run the evaluation actors, ``parallel`` at a time; a failed one stops the evaluation."""
    logs.mkdir(parents=True, exist_ok=True)
    pending, running = list(jobs), []
    while pending or running:
        while pending and len(running) < parallel:
            name, settings = pending.pop(0)
            running.append(spawn(name, "eval-actor", ["eval-actor"], settings, logs / f"{name}.log"))
        time.sleep(0.2)
        for child in list(running):
            code = child.process.poll()
            if code is None:
                continue
            running.remove(child)
            child.log_file.close()
            if code != 0:
                for other in running:
                    other.process.terminate()
                raise ModecError(f"evaluation actor {child.name} exited with code {code}:\n{child.tail()}")
            log.info("evaluation actor %s done", child.name)
