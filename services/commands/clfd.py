"""``modec clfd train | eval | sweep``: continual learning from demonstration with hypernetworks (seed 001).

* ``modec clfd train``: one configuration (HN/CHN x NODE/sNODE, optimiser, initialiser, layers) learns the tasks
  of RoboTasks9 (``sequence.txt`` order) or LASA one after another, with one or more seeds trained together;
  writes ``run.json`` (every seed's errors, accuracies, Appendix B row), one checkpoint per seed
  (``seed<N>.safetensors``) and ``errors.png`` (error against task).
* ``modec clfd eval``: reloads a train folder's checkpoints, regenerates every task's trajectories from the
  demonstrations' starts, and writes ``eval.json`` and ``trajectories.png``.
* ``modec clfd sweep``: the seed's experiments (optimiser, initialiser, architecture) over the four systems with
  5 seeds; ``runs/<id>.json`` per configuration (resumable), then ``report.md`` / ``report.json`` and PNGs
  (:mod:`modec.clfd.sweep`).

Presets (:data:`modec.clfd.config.RUN_PRESETS`): ``small`` (the default: sized so the three sweeps finish within an
hour on this 2-core machine) and ``seed`` (the seed's sizes and 40,000 iterations per task; not meant to finish
on a CPU).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from modec.errors import ConfigError
from modec.reporting.progress import ProgressBar
from modec.runtime import configure_logging
from modec.settings import CommandSettings

log = logging.getLogger("modec.clfd")

Preset = Literal["small", "seed"]
Dataset = Literal["robottasks9", "lasa"]
Experiment = Literal["optimiser", "initialiser", "architecture"]
Layers = Literal[2, 3, 4, 8]


class _Schedule(CommandSettings):
    """What both train and sweep take: the preset and what may replace its schedule and data grid."""

    preset: Preset = Field(default="small", description="sizes and schedule: small (fits this machine) or seed")
    dataset: Dataset = Field(default="robottasks9", description="demonstrations: robottasks9 (9 tasks) or lasa (26)")
    tasks: list[str] = Field(default=[], description="task names in training order; empty: the dataset's order")
    demos: list[int] = Field(default=[], description="demonstration indices to use; empty: all")
    iterations: int | None = Field(default=None, ge=1, description="iterations per task; none: the preset's")
    lr: float | None = Field(default=None, gt=0, description="learning rate of every optimiser; none: the preset's")
    stride: int | None = Field(default=None, ge=1, description="keep every stride-th step; none: the preset's")
    method: Literal["euler", "rk4"] | None = Field(default=None, description="ODE solver; none: the preset's")
    threads: int = Field(default=1, ge=1, description="torch CPU threads per training process")
    log_level: str = Field(default="INFO", description="logging level")

    def overrides(self) -> dict[str, object]:
        return {
            "iterations": self.iterations,
            "lr": self.lr,
            "stride": self.stride,
            "method": self.method,
            "demos": list(self.demos),
            "tasks": list(self.tasks),
        }

    def check_data(self) -> None:
        """Unknown task names or demonstrations stop the start with the names that exist."""
        from modec.clfd.config import RUN_PRESETS
        from modec.clfd.data import load_tasks

        try:
            load_tasks(self.dataset, self.tasks or None, stride=self.stride or RUN_PRESETS[self.preset].stride,
                       demos=self.demos or None)  # fmt: skip
        except ValueError as e:
            raise ConfigError(f"--tasks / --demos / --stride: {e}") from None


class ClfdTrainSettings(_Schedule):
    """Continual training of one configuration over a dataset's tasks, with one or more seeds."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_TRAIN_")

    hypernet: Literal["hn", "chn"] = Field(
        default="hn",
        description="hypernetwork: hn or chn (chunked); at the small preset HN + sNODE remembers best (ACC 0.61 "
        "against the CHN's 0.27, docs/clfd-sweep)",
    )
    target: Literal["node", "snode"] = Field(default="snode", description="target network: node or snode (stable)")
    optimiser: Literal["adam", "rmsprop", "sgd"] = Field(default="adam", description="optimiser (seed 3.3)")
    initialiser: Literal["kaiming", "xavier", "pwi"] = Field(default="kaiming", description="initialiser (seed 3.2)")
    hypernet_layers: Layers | None = Field(default=None, description="Table A.2/A.3 hypernetwork depth; none: 3")
    target_layers: Layers | None = Field(default=None, description="Table A.2/A.3 target depth; none: 3")
    seed: int = Field(default=0, ge=0, description="first seed")
    seeds: int = Field(default=1, ge=1, description="seeds seed, seed + 1, ..., trained together")
    out: Path = Field(default=Path("runs/clfd"), description="folder for run.json, checkpoints and errors.png")
    max_minutes: float | None = Field(
        default=None, gt=0, description="stop after this long: the task in training is cut short and evaluated"
    )


class ClfdEvalSettings(CommandSettings):
    """Regenerate every task of a trained folder from its checkpoints and score it."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_EVAL_")

    run: Path = Field(default=Path("runs/clfd"), description="folder written by modec clfd train")
    log_level: str = Field(default="INFO", description="logging level")


class ClfdSweepSettings(_Schedule):
    """The seed's experiments as sweeps over the four systems, then the Appendix B tables and plots."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_SWEEP_")

    experiments: list[Experiment] = Field(
        default=["optimiser", "initialiser", "architecture"], description="which of the seed's experiments"
    )
    seeds: int = Field(default=5, ge=1, description="seeds 0..N-1 per configuration (seed 4.3: 5)")
    jobs: int = Field(default=2, ge=1, description="configurations trained at once (one process each)")
    out: Path = Field(default=Path("runs/clfd-sweep"), description="folder for runs/, report.md, report.json, PNGs")
    report_only: bool = Field(default=False, description="only tabulate the runs already in --out/runs")

    @model_validator(mode="after")
    def _experiments_named_once(self) -> ClfdSweepSettings:
        if len(set(self.experiments)) != len(self.experiments):
            raise ValueError(f"experiments repeats a name: {self.experiments}")
        return self


# --------------------------------------------------------------------------- train


def _errors_plot(results: list, path: Path) -> Path:
    """DTW (and quaternion) error of every seen task after each task: median and quartiles over seeds, demos."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    quat = results[0].quaternion_errors is not None
    fig, axes = plt.subplots(1, 2 if quat else 1, figsize=(11 if quat else 6, 4), squeeze=False)
    names = results[0].task_names
    for col, attr in enumerate(["dtw_errors", "quaternion_errors"][: 2 if quat else 1]):
        e = np.stack([getattr(r, attr) for r in results])  # seeds, n, n, demos
        ax = axes[0][col]
        for j, name in enumerate(names):  # one line per task, from when it was learned
            values = e[:, j:, j, :].transpose(1, 0, 2).reshape(len(names) - j, -1)
            values = np.where(np.isposinf(values), np.nan, values)
            x = np.arange(j + 1, len(names) + 1)
            (line,) = ax.plot(x, np.nanmedian(values, axis=1), marker="o", label=name)
            q1, q3 = np.nanpercentile(values, [25, 75], axis=1)
            ax.fill_between(x, q1, q3, alpha=0.15, color=line.get_color())
        if attr == "dtw_errors":
            thr = results[0].default_threshold()
            ax.scatter(np.arange(1, len(names) + 1), thr, marker="_", s=300, color="black", label="threshold")
        ax.set_xlabel("tasks trained")
        ax.set_ylabel("DTW error (position units)" if attr == "dtw_errors" else "quaternion error (rad)")
        ax.set_yscale("log")
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{results[0].dataset}: error of each task as later tasks are learned")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_train(s: ClfdTrainSettings) -> int:
    import torch

    from modec.clfd.sweep import RunSpec, prepare_run
    from modec.clfd.training import train_continual_seeds
    from modec.files import write_json_atomic

    configure_logging(s.log_level)
    torch.set_num_threads(s.threads)
    spec = RunSpec(s.hypernet, s.target, s.optimiser, s.initialiser, s.hypernet_layers, s.target_layers)
    try:
        tasks, config, stride, method = prepare_run(spec, s.preset, s.dataset, s.overrides())
    except ValueError as e:
        raise ConfigError(f"--tasks / --demos / --stride: {e}") from None
    seeds = list(range(s.seed, s.seed + s.seeds))
    log.info(
        "%s %s+%s, %s, %s; %d tasks x %d iterations, seeds %s, %d points per trajectory",
        s.preset, s.hypernet, s.target, s.optimiser, s.initialiser, len(tasks), config.train.iterations, seeds,
        tasks[0].num_steps,
    )  # fmt: skip
    bar = ProgressBar(len(tasks) * config.train.iterations, "clfd train")
    started = time.perf_counter()
    results = train_continual_seeds(
        tasks, config, seeds=seeds, method=method, progress=lambda d, _t, n: bar.update(d, n)
    )
    bar.close()
    wall = time.perf_counter() - started
    s.out.mkdir(parents=True, exist_ok=True)
    for r in results:
        r.save(s.out / f"seed{r.seed}.safetensors")
    summaries = [r.summary() for r in results] if len(tasks) >= 2 else []
    record = {
        "settings": json.loads(s.model_dump_json()),
        "stride": stride,
        "method": method,
        "wall_s": wall,
        "checkpoints": [f"seed{r.seed}.safetensors" for r in results],
        "results": [r.to_dict() for r in results],
        "mean_summary": {k: float(np.mean([x[k] for x in summaries])) for k in summaries[0]} if summaries else None,
    }
    write_json_atomic(s.out / "run.json", record)
    _errors_plot(results, s.out / "errors.png")
    final = np.stack([r.dtw_errors[-1] for r in results])
    thr = results[0].default_threshold()
    cut = " (stopped by --max-minutes: the last task is cut short)" if results[0].stopped else ""
    print(f"trained {len(results[0].task_names)} tasks x {len(seeds)} seeds in {wall:.1f} s -> {s.out}{cut}")
    print("task                      DTW after last task: median [IQR]   threshold   accurate")
    for j, name in enumerate(results[0].task_names):
        v = final[:, j, :].reshape(-1)
        q1, q2, q3 = np.percentile(v[np.isfinite(v)], [25, 50, 75]) if np.any(np.isfinite(v)) else [np.nan] * 3
        print(f"{name:<25} {q2:10.2f} [{q1:.2f}, {q3:.2f}]   {thr[j]:9.2f}   {np.mean(v <= thr[j]):.2f}")
    if record["mean_summary"]:
        print("mean over seeds: " + ", ".join(f"{k} {v:.3f}" for k, v in record["mean_summary"].items()))
    return 0


# --------------------------------------------------------------------------- eval


def _trajectory_plot(panels: list[tuple[str, np.ndarray, np.ndarray]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(5, len(panels))
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for ax, (name, demo, pred) in zip(axes.flat, panels, strict=False):
        ax.set_visible(True)
        for k in range(demo.shape[0]):
            ax.plot(demo[k, :, 0], demo[k, :, 1], color="0.6", lw=1)
            ax.plot(pred[k, :, 0], pred[k, :, 1], color="tab:red", lw=1)
        ax.scatter(demo[:, -1, 0], demo[:, -1, 1], marker="*", color="black", s=30, zorder=3)
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle("demonstrations (grey) and generated trajectories (red) from the same starts, x-y plane; * goal")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run_eval(s: ClfdEvalSettings) -> int:
    from modec.clfd.checkpoint import CheckpointError, load
    from modec.clfd.metrics import dtw_error, quaternion_error
    from modec.clfd.results import SPREAD_FACTOR, demonstration_spread
    from modec.clfd.training import predict
    from modec.files import write_json_atomic

    configure_logging(s.log_level)
    paths = sorted(s.run.glob("seed*.safetensors"))
    if not paths:
        raise ConfigError(f"no checkpoint seed<N>.safetensors in {s.run} (write one with modec clfd train --out)")
    report: dict[str, object] = {"run": str(s.run), "seeds": {}}
    panels = []
    print("seed  task                      DTW (median over demos)  threshold  accurate  quat. error")
    for path in paths:
        try:
            ckpt = load(path)
        except CheckpointError as e:
            raise ConfigError(str(e)) from None
        rows = []
        for j, name in enumerate(ckpt.task_names):
            prepared = ckpt.load_task(j)  # read once: regenerated from and scored against the same demonstrations
            task = prepared.task
            positions, quaternions = predict(ckpt.hnet, ckpt.target, j, prepared, ckpt.method)
            dtw = [dtw_error(positions[k], task.positions[k]) for k in range(task.num_demos)]
            quat = (
                [quaternion_error(quaternions[k], task.quaternions[k]) for k in range(task.num_demos)]
                if quaternions is not None and task.quaternions is not None
                else None
            )
            threshold = SPREAD_FACTOR * demonstration_spread(task)
            accurate = float(np.mean(np.asarray(dtw) <= threshold))
            rows.append({"task": name, "dtw": dtw, "quaternion": quat, "threshold": threshold, "accurate": accurate})
            q = f"{np.median(quat):.4f}" if quat is not None else "-"
            print(f"{path.stem:<5} {name:<25} {np.median(dtw):12.2f}   {threshold:14.2f}  {accurate:8.2f}  {q}")
            if path == paths[0]:
                panels.append((name, task.positions, positions))
        report["seeds"][path.stem] = rows  # type: ignore[index]
    write_json_atomic(s.run / "eval.json", report)
    _trajectory_plot(panels, s.run / "trajectories.png")
    print(f"wrote {s.run / 'eval.json'} and {s.run / 'trajectories.png'}")
    return 0


# --------------------------------------------------------------------------- sweep


def run_sweep(s: ClfdSweepSettings) -> int:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from modec.clfd.sweep import build_report, train_spec, unique_specs

    configure_logging(s.log_level)
    runs_dir = s.out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    specs = sorted(unique_specs(s.experiments), key=lambda x: -x.cost())
    pending = [x for x in specs if not (runs_dir / f"{x.id}.json").is_file()]
    if not s.report_only and pending:
        s.check_data()
        log.info("%d configurations x %d seeds to train (%d done before), %d at once", len(pending), s.seeds,
                 len(specs) - len(pending), s.jobs)  # fmt: skip
        started = time.perf_counter()
        ctx = multiprocessing.get_context("spawn")
        kwargs = {"preset": s.preset, "seeds": list(range(s.seeds)), "out": runs_dir, "dataset": s.dataset,
                  "threads": s.threads, "overrides": s.overrides()}  # fmt: skip
        done = 0
        with ProcessPoolExecutor(max_workers=s.jobs, mp_context=ctx) as pool:
            futures = {pool.submit(train_spec, spec, **kwargs): spec for spec in pending}
            try:
                remaining = set(futures)
                while remaining:
                    finished, remaining = wait(remaining, return_when=FIRST_COMPLETED)
                    for f in finished:
                        record = f.result()  # a failed configuration stops the sweep with its error
                        done += 1
                        log.info("[%d/%d] %s: %.0f s (%.0f s since start)", done, len(pending), record["id"],
                                 record["wall_s"], time.perf_counter() - started)  # fmt: skip
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)
                raise
        log.info("trained %d configurations in %.0f s", len(pending), time.perf_counter() - started)
    report = build_report(runs_dir, s.experiments, s.out)
    print((s.out / "report.md").read_text())
    print(f"report: {s.out / 'report.md'}, {len(report['images'])} PNGs in {s.out}")
    return 0
