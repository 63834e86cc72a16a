"""``modec study``: train every policy with every seed through ``modec up``, evaluate every trained
run with ``modec eval`` on one grid, and report the comparison with intervals over the runs
(:mod:`modec.evaluation.study`).

    modec study --policies static,modec,dsnet,d2nn,drnet,rlaa --seeds 5 --out runs/study

Every option ``modec study`` does not know is ``modec up``'s and goes to every run (``--learning
sac``, ``--tasks reach-v3``, ``--steps 2000``); they are checked before anything starts. The folder
holds ``runs/POLICY-sSEED`` (each a ``modec up`` run folder), ``evals/POLICY-sSEED`` (each a
``modec eval`` folder, with ``job.json``: the wall times) and ``study.md``, ``study.json`` and the
PNGs. A finished run and a finished evaluation are kept, so a study that was stopped goes on where
it stopped (a run stopped half way is resumed from its checkpoint).
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.errors import ConfigError
from modec.evaluation import grid as evaluation
from modec.evaluation import study as report
from modec.files import read_json, write_json_atomic
from modec.runtime import configure_logging
from modec.settings import CommandSettings, PolicyName, check_budget_spec, check_device
from modec.sources import load
from services.commands.up import run_finished
from services.process import child_environment

log = logging.getLogger("modec.study")

STUDY_GRID: tuple[str, ...] = (
    *(f"orin@{spec}" for spec in evaluation.DEFAULT_GRID["orin"]),
    *(f"xavier@{spec}" for spec in evaluation.DEFAULT_GRID["xavier"]),
    *(f"nano@{spec}" for spec in evaluation.DEFAULT_GRID["nano"]),
    report.UNCONSTRAINED,
)
"""Orin at Table A.12's fixed 8 to 16 ms and its Table A.13 rows, Xavier's and Nano's rows, and the
unconstrained cell every retained success is taken against."""

SIX = ["static", "modec", "dsnet", "d2nn", "drnet", "rlaa"]
STUDY_OWN_UP = {"policy": "--policies", "seed": "--seeds", "out": "--out", "resume": "(a study resumes by itself)"}
"""``modec up`` settings the study sets for each run, and what to give the study instead."""


class StudySettings(CommandSettings):
    """Train each policy with each seed through modec up, evaluate every run on one grid, report.

    Every option not listed here is modec up's and goes to every run (see modec up --help).
    """

    model_config = SettingsConfigDict(env_prefix="MODEC_STUDY_")

    policies: list[PolicyName] = Field(default=SIX, description="policies to compare")
    seeds: int = Field(default=5, ge=1, description="training runs per policy (seeds 0 to N - 1)")
    out: Path = Field(default=Path("runs/study"), description="the study's folder (runs, evaluations, report)")
    jobs: int = Field(default=1, ge=1, description="runs (training, then its evaluation) at a time")
    constraints: list[str] = Field(
        default=list(STUDY_GRID),
        description=(
            "the evaluation grid, DEVICE@SPEC entries as modec eval takes them; the default: Orin at fixed 8 to "
            f"16 ms and its Table A.13 rows, Xavier's and Nano's rows, and {report.UNCONSTRAINED}"
        ),
    )
    goals: int = Field(default=10, ge=1, le=50, description="evaluation goals per task in every cell")
    eval_parallel: int = Field(default=2, ge=1, description="evaluation actor processes of each modec eval")
    up_args: list[str] = Field(
        default=[], description="modec up options for every run (every option the study does not know lands here)"
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")

    @field_validator("constraints")
    @classmethod
    def _cells(cls, value: list[str]) -> list[str]:
        for entry in value:
            device, spec = evaluation.split_constraint(entry)
            if device is None:
                raise ConfigError(f"--constraints {entry}: name the device, DEVICE@SPEC (e.g. orin@{entry})")
            try:
                check_device(device)
                check_budget_spec(spec)
            except ConfigError as error:
                raise ConfigError(f"--constraints {entry}: {error}") from None
        if len(set(value)) != len(value):
            raise ConfigError(f"--constraints names a cell twice: {value}")
        return value

    @field_validator("policies")
    @classmethod
    def _policies(cls, value: list[str]) -> list[str]:
        if not value:
            raise ConfigError("--policies is empty: name at least one policy")
        if len(set(value)) != len(value):
            raise ConfigError(f"--policies names a policy twice: {value}")
        return value


def split_arguments(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """The study's own options (every field of :class:`StudySettings`, and ``--help``) and the rest,
    which are modec up's. An option's value is the next token unless it is given as ``--name=value``."""
    own_flags = {"--help", "-h"} | {f"--{name.replace('_', '-')}" for name in StudySettings.model_fields}
    own: list[str] = []
    rest: list[str] = []
    target = rest
    for token in argv:
        if token.startswith("-"):
            target = own if token.split("=", 1)[0] in own_flags else rest
        target.append(token)
    return own, rest


def forward_up_arguments(argv: Sequence[str]) -> list[str]:
    """The study's command line with every modec up option moved into ``--up-args`` (JSON)."""
    own, rest = split_arguments(argv)
    if rest and any(t.split("=", 1)[0] == "--up-args" for t in own):
        raise ConfigError(f"give modec up's options either directly or in --up-args, not both (directly: {rest})")
    return [*own, "--up-args", json.dumps(rest)] if rest else own


def check_up_arguments(s: StudySettings) -> None:
    """Load modec up's settings of every policy's runs now, so a bad option stops the study before
    anything starts (the message names the option)."""
    from services.commands.up import UpSettings

    for token in s.up_args:
        name = token.split("=", 1)[0].removeprefix("--").replace("-", "_")
        if name in STUDY_OWN_UP:
            raise ConfigError(
                f"--{name.replace('_', '-')} is set by modec study for each run: give {STUDY_OWN_UP[name]}"
            )
    for policy in s.policies:
        load(UpSettings, [*s.up_args, "--policy", policy, "--seed", "0"], prog="modec study (modec up)")


def run_name(policy: str, seed: int) -> str:
    return f"{policy}-s{seed}"


class Study:
    """The study's jobs: each trains one (policy, seed) if it is not trained yet, then evaluates it."""

    def __init__(self, s: StudySettings) -> None:
        self.s = s
        self.modec = [sys.executable, "-m", "services.cli"]
        self.tag = hashlib.sha1(str(s.out.resolve()).encode()).hexdigest()[:6]  # run ids apart from another study's

    def _call(self, argv: list[str], log_path: Path, what: str) -> float:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        started = time.monotonic()
        with log_path.open("a") as out:
            code = subprocess.call([*self.modec, *argv], stdout=out, stderr=subprocess.STDOUT, env=child_environment())
        if code != 0:
            tail = log_path.read_text()[-1500:]
            raise ConfigError(f"{what} failed (exit {code}); see {log_path}:\n{tail}")
        return time.monotonic() - started

    def job(self, policy: str, seed: int) -> dict[str, float]:
        name = run_name(policy, seed)
        run, evaluated = self.s.out / "runs" / name, self.s.out / "evals" / name
        times = {"train_s": 0.0, "eval_s": 0.0}
        if not run_finished(run):
            argv = ["up", *self.s.up_args, "--policy", policy, "--seed", str(seed), "--out", str(run)]
            argv += ["--run-id", f"study-{self.tag}-{name}", "--no-rerun"]
            if run.exists():
                argv.append("--resume")
            times["train_s"] = self._call(argv, self.s.out / "logs" / f"{name}-up.log", f"modec up for {name}")
        if not (evaluated / "eval.json").is_file():
            if evaluated.exists():  # an evaluation that was stopped: start it again, from nothing
                shutil.rmtree(evaluated)
            argv = ["eval", str(run), "--constraints", ",".join(self.s.constraints), "--goals", str(self.s.goals)]
            argv += ["--parallel", str(self.s.eval_parallel), "--out", str(evaluated)]
            times["eval_s"] = self._call(argv, self.s.out / "logs" / f"{name}-eval.log", f"modec eval of {name}")
            write_json_atomic(evaluated / "job.json", times)
        return times

    def run(self) -> list[report.RunRows]:
        pairs = [(p, seed) for seed in range(self.s.seeds) for p in self.s.policies]  # seed by seed: early seeds first
        pending = [
            (p, seed) for p, seed in pairs if not (self.s.out / "evals" / run_name(p, seed) / "eval.json").is_file()
        ]
        kept = len(pairs) - len(pending)
        if kept:
            log.info("%d of %d runs trained and evaluated before: kept", kept, len(pairs))
        started = time.monotonic()
        with ThreadPoolExecutor(max_workers=self.s.jobs) as pool:  # each job is processes: threads only wait
            futures = {pool.submit(self.job, p, seed): (p, seed) for p, seed in pending}
            try:
                for done, future in enumerate(as_completed(futures), 1):
                    (policy, seed), times = futures[future], future.result()
                    left = len(pending) - done
                    elapsed = time.monotonic() - started
                    eta = elapsed / done * left  # the jobs so far, at the study's own parallelism
                    print(
                        f"[{done + kept}/{len(pairs)}] {run_name(policy, seed)}: trained in {times['train_s']:.0f} s, "
                        f"evaluated in {times['eval_s']:.0f} s; about {eta / 60:.0f} min left",
                        flush=True,
                    )
            except BaseException:
                pool.shutdown(cancel_futures=True)  # a failed job stops the study: start no more
                raise
        runs = []
        for policy, seed in pairs:
            rows = read_json(self.s.out / "evals" / run_name(policy, seed) / "eval.json")["rows"]
            runs.append(report.RunRows(policy, seed, rows))
        return runs


def run_study(s: StudySettings) -> int:
    configure_logging(s.log_level)
    check_up_arguments(s)
    s.out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    runs = Study(s).run()
    analysis = report.analyse(runs)
    job_files = {run_name(r.policy, r.seed): s.out / "evals" / run_name(r.policy, r.seed) / "job.json" for r in runs}
    meta = {
        "policies": s.policies,
        "seeds": s.seeds,
        "goals": s.goals,
        "constraints": s.constraints,
        "up_args": s.up_args,
        "wall_s": round(time.monotonic() - started, 1),
        "jobs": {name: read_json(path) for name, path in job_files.items() if path.is_file()},
    }
    write_json_atomic(s.out / "study.json", {**meta, "statistics": report.STATISTICS, **analysis})
    text = report.markdown(analysis, meta)
    (s.out / "study.md").write_text(text)
    written = report.plots(analysis, s.out)
    print(text)
    print("written: " + ", ".join(str(p) for p in [s.out / "study.md", s.out / "study.json", *written]))
    return 0


__all__ = ["STUDY_GRID", "StudySettings", "forward_up_arguments", "run_study", "split_arguments"]
