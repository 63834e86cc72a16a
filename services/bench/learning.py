"""Learning side by side: variants of modec's training (and Stable-Baselines3's SAC) at equal env
steps on the same tasks, each trained with several seeds and evaluated on the same goals, with
intervals over the training runs.

    python -m services.bench.learning --out runs/sac-vs-sb3 --steps 60000 --seeds 3 \\
        --sb3-python /tmp/sb3-venv/bin/python \\
        --variant sac='--learning sac --no-obs-norm --cut-after-success null'

A variant is ``NAME=OPTIONS``: the options ``modec up`` gets beside the fixed ones (``--steps`` /
actors each, ``--seed``, the constraint ``fixed:1000`` on every device so that no step misses its
deadline and what is compared is learning alone, no evaluation during training). ``modec up``'s
other defaults are the main job's, DAgger among them: the seed's SAC protocol is ``--learning sac
--no-obs-norm --cut-after-success null``. Every trained run
is evaluated by ``modec eval RUN --devices orin --constraints fixed:1000 --goals G --seeds 1``; the
Stable-Baselines3 side (``services/bench/sb3_learning.py``, run by ``--sb3-python``) trains on one
env visiting the tasks round-robin (SB3's SAC, MLP [256, 256], replay ratio 1 / ``--sb3-train-freq``,
batch ``--sb3-batch``) and is evaluated on the very same goals (``modec.envs.sample_goals`` of the
run's seed). Runs already finished in ``--out`` are kept (an interrupted comparison goes on);
``--jobs N`` trains N runs at once (each keeps its replay ratio: sharing the cores changes only the
wall time, which the report's train seconds then include).
Writes ``learning.json`` and ``learning.md``: per system the mean success over tasks and runs with
its stratified-bootstrap 95% interval over runs (:func:`modec.stats.mean_over_runs`),
per task likewise, the wall time of each run, and the probability that a run of each system beats
one of the first (SB3 when it is there; rliable's probability of improvement over the tasks).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from modec.envs import resolve_tasks
from modec.stats import improvement_probability, mean_over_runs
from services.process import child_environment

DEVICES = ("orin", "xavier", "nano")
NO_DEADLINE = "fixed:1000"
SEED_PROTOCOL = "--learning sac --no-obs-norm --cut-after-success null"  # modec up's options for the seed's SAC
ROOT = Path(__file__).resolve().parents[2]


def _run(command: list[str], log: Path, env: dict[str, str] | None = None) -> float:
    """Run ``command`` with its output in ``log``; its wall seconds (an error names the log)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    with log.open("w") as out:
        code = subprocess.call(command, stdout=out, stderr=subprocess.STDOUT, env=env or child_environment())
    if code != 0:
        raise SystemExit(f"{' '.join(command[:6])} ... exited with {code}; see {log}")
    return time.monotonic() - started


def modec_run(out: Path, name: str, options: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    """Train and evaluate one variant with one seed (kept if ``result.json`` is there)."""
    folder = out / f"{name}-{seed}"
    result_path = folder / "result.json"
    if result_path.exists():
        return json.loads(result_path.read_text())
    run = folder / "run"
    budgets = json.dumps(dict.fromkeys(DEVICES, NO_DEADLINE))
    modec = [sys.executable, "-m", "services.cli"]
    up = [*modec, "up", "--out", str(run), "--tasks", args.tasks, "--devices", ",".join(DEVICES)]
    up += ["--steps", str(args.steps // len(DEVICES)), "--seed", str(seed), "--budget-presets", budgets]
    up += ["--eval.every", "0", "--no-rerun", *shlex.split(options)]
    if run.exists():  # an interrupted run: start it again
        shutil.rmtree(run)
    train_s = _run(up, folder / "up.log")
    evaluation = folder / "eval"
    ev = [*modec, "eval", str(run), "--devices", "orin", "--constraints", NO_DEADLINE]
    ev += ["--goals", str(args.goals), "--seeds", "1", "--out", str(evaluation)]
    _run(ev, folder / "eval.log")
    successes: dict[str, list[bool]] = {}
    for row in json.loads((evaluation / "eval.json").read_text())["rows"]:
        for episode in row["goals"]:
            successes.setdefault(episode["task"], []).append(bool(episode["success"]))
    summary = json.loads((run / "summary.json").read_text())
    result = {
        "system": name,
        "options": options,
        "seed": seed,
        "steps": summary["learner"]["transitions_received"],
        "train_s": round(train_s, 1),
        "updates": summary["learner"]["updates"],
        "successes": successes,
    }
    result_path.write_text(json.dumps(result, indent=1))
    return result


def sb3_run(out: Path, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    folder = out / f"sb3-{seed}"
    if (folder / "result.json").exists():
        return json.loads((folder / "result.json").read_text())
    command = [args.sb3_python, str(ROOT / "services" / "bench" / "sb3_learning.py"), "--tasks", args.tasks]
    command += ["--steps", str(args.steps), "--seed", str(seed), "--goals", str(args.goals)]
    command += ["--train-freq", str(args.sb3_train_freq), "--batch", str(args.sb3_batch), "--out", str(folder)]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "shared"), "OPENBLAS_NUM_THREADS": "1"}
    wall = _run(command, folder / "sb3.log", env)
    result = json.loads((folder / "result.json").read_text())
    result["wall_s"] = round(wall, 1)
    return result


def table(results: list[dict[str, Any]], tasks: tuple[str, ...]) -> tuple[str, dict[str, Any]]:
    """The Markdown report and its JSON: per system, mean success over tasks and runs, per task."""
    systems = list(dict.fromkeys(r["system"] for r in results))
    report: dict[str, Any] = {}
    lines = [
        "| system | runs | mean success [95% CI] | P(beats the first) | train s (mean) | " + " | ".join(tasks) + " |"
    ]
    lines.append("|" + "---|" * (5 + len(tasks)))

    def scores_of(system: str) -> np.ndarray:
        runs = [r for r in results if r["system"] == system]
        return np.array([[np.mean(r["successes"][t]) for t in tasks] for r in runs])

    first = scores_of(systems[0])
    for system in systems:
        runs = [r for r in results if r["system"] == system]
        scores = scores_of(system)
        beats = improvement_probability(scores, first) if system != systems[0] else None
        overall = mean_over_runs(scores)
        per_task = [mean_over_runs(scores[:, [i]]) for i in range(len(tasks))]
        train_s = float(np.mean([r["train_s"] for r in runs]))
        report[system] = {
            "runs": len(runs),
            "options": runs[0].get("options", "stable-baselines3"),
            "mean": overall.as_dict(count="runs"),
            "by_task": {t: e.as_dict(count="runs") for t, e in zip(tasks, per_task, strict=True)},
            "by_run": {str(r["seed"]): float(np.mean([np.mean(r["successes"][t]) for t in tasks])) for r in runs},
            "train_s": round(train_s, 1),
            **({f"beats_{systems[0]}": beats.as_dict("probability", count="runs")} if beats else {}),
        }
        cells = " | ".join(f"{e.value:.0%}" for e in per_task)
        lines.append(
            f"| {system} | {len(runs)} | {overall.value:.1%} [{overall.lo:.1%}, {overall.hi:.1%}] | "
            f"{f'{beats.value:.2f} [{beats.lo:.2f}, {beats.hi:.2f}]' if beats else '-'} | {train_s:.0f} | {cells} |"
        )
    return "\n".join(lines), report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--tasks", default="seed10")
    parser.add_argument("--steps", type=int, default=60_000, help="env steps of every run, all actors together")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--goals", type=int, default=10, help="evaluation goals per task")
    parser.add_argument("--variant", action="append", default=[], help="NAME=OPTIONS of modec up (repeatable)")
    parser.add_argument("--sb3-python", default=None, help="an interpreter with stable-baselines3 (none: no SB3)")
    parser.add_argument("--sb3-train-freq", type=int, default=4)
    parser.add_argument("--sb3-batch", type=int, default=128)
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at once")
    args = parser.parse_args()
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    variants = [v.split("=", 1) if "=" in v else (v, "") for v in args.variant] or [("sac", SEED_PROTOCOL)]
    tasks = resolve_tasks(args.tasks)
    args.out.mkdir(parents=True, exist_ok=True)
    jobs: list[tuple[str | None, str, int]] = []  # (variant, its options, seed) in the report's order; None: SB3
    for seed in range(args.seeds):
        if args.sb3_python:
            jobs.append((None, "", seed))
        jobs += [(name, options, seed) for name, options in variants]

    def one(job: tuple[str | None, str, int]) -> dict[str, Any]:
        name, options, seed = job
        result = sb3_run(args.out, seed, args) if name is None else modec_run(args.out, name, options, seed, args)
        print(f"{name or 'sb3'} seed {seed}: done", flush=True)
        return result

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:  # a failed run's SystemExit comes out of map
        results = list(pool.map(one, jobs))
    markdown, report = table(results, tasks)
    meta = {"tasks": list(tasks), "steps": args.steps, "seeds": args.seeds, "goals_per_task": args.goals}
    (args.out / "learning.json").write_text(json.dumps({**meta, "systems": report}, indent=1))
    (args.out / "learning.md").write_text(
        f"# Learning side by side: {args.steps} env steps, {args.seeds} seeds, {args.goals} goals per task\n\n"
        + markdown
        + "\n"
    )
    print(markdown)


if __name__ == "__main__":
    main()
