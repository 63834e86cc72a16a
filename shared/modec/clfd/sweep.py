"""The seed's three experiments (seed 4.3) as sweeps, and their report in the shape of the seed's Appendix B.

* :class:`RunSpec` -- one configuration (system x optimiser x initialiser x layers), trained with every seed at
  once (:func:`~modec.clfd.training.train_continual_seeds`) by :func:`train_spec`, which writes
  ``runs/<id>.json``.
* :func:`experiment_specs` -- experiment 1 (optimisers, Kaiming, 3 layers), 2 (initialisers, Adam, 3 layers; its
  Kaiming runs are experiment 1's Adam runs) and 3 (hypernetwork x target layers in {2, 3, 4, 8}, Adam, Kaiming,
  Tables A.2/A.3), each over the four systems HN/CHN x NODE/sNODE.
* :func:`build_report` -- per experiment the Appendix B tables (rows HN and CHN; ACC, REM, MS, TE, FS, SSS, CL_sco,
  CL_stab), error tables, line plots of error against task (Fig. 5.1a), and for experiment 3 heatmaps of the median
  DTW error with the IQR as an inner square (Fig. 5.7), as ``report.md``, ``report.json`` and PNGs.

Aggregation (the seed's, where it says; choices otherwise):

* Criteria are computed per seed and averaged over the seeds; CL_sco and CL_stab are taken over the averages
  (:func:`~modec.clfd.metrics.cl_summary`). FS compares the HN and the CHN of one table, as the seed's tables do.
* Line plots: after training task m, the errors of every task seen so far (l <= m), every demonstration and every
  seed pooled; the line is their median, the band their quartiles.
* Heatmaps and error tables: the errors after the last task, of all tasks, demonstrations and seeds pooled.
* The gate: a system's comparisons count only when Adam (Kaiming, 3 layers) learns the first task: the median over
  seeds and demonstrations of task 1's DTW error right after task 1 is at most task 1's accuracy threshold
  (:data:`~modec.clfd.results.SPREAD_FACTOR` x its demonstration spread).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from modec.clfd.config import ARCHITECTURE_LAYERS, RUN_PRESETS, ClfdConfig, HypernetKind, TargetKind, run_config
from modec.clfd.data import Task
from modec.clfd.metrics import (
    cl_score,
    cl_stability,
    final_model_size,
)

Array = NDArray[np.float64]

HYPERNETS: tuple[HypernetKind, ...] = ("hn", "chn")
TARGETS: tuple[TargetKind, ...] = ("node", "snode")
SYSTEMS: tuple[tuple[HypernetKind, TargetKind], ...] = (
    ("hn", "node"),
    ("chn", "node"),
    ("hn", "snode"),
    ("chn", "snode"),
)
OPTIMISERS: tuple[str, ...] = ("adam", "rmsprop", "sgd")  # seed 4.3.1
INITIALISERS: tuple[str, ...] = ("kaiming", "xavier", "pwi")  # seed 4.3.2
EXPERIMENTS: tuple[str, ...] = ("optimiser", "initialiser", "architecture")
CRITERIA: tuple[str, ...] = ("ACC", "REM", "MS", "TE", "FS", "SSS", "CL_sco", "CL_stab")
LABELS = {"adam": "Adam", "rmsprop": "RMSProp", "sgd": "SGD", "kaiming": "Kaiming", "xavier": "Xavier", "pwi": "PWI"}
TARGET_LABELS = {"node": "NODE", "snode": "sNODE"}


@dataclass(frozen=True)
class RunSpec:
    """One configuration of a sweep; ``hypernet_layers``/``target_layers`` None: Table A.1's 3 layers."""

    hypernet: HypernetKind
    target: TargetKind
    optimiser: str = "adam"
    initialiser: str = "kaiming"
    hypernet_layers: int | None = None
    target_layers: int | None = None

    @property
    def id(self) -> str:
        base = f"{self.hypernet}-{self.target}-{self.optimiser}-{self.initialiser}"
        if self.hypernet_layers is None and self.target_layers is None:
            return base
        return f"{base}-h{self.hypernet_layers}-t{self.target_layers}"

    @property
    def system(self) -> str:
        return f"{self.hypernet}-{self.target}"

    def cost(self) -> float:
        """A rough relative cost, to start the longest runs first."""
        target = 4.0 if self.target == "snode" else 1.0
        chunked = 1.6 if self.hypernet == "chn" else 1.0
        layers = ((self.hypernet_layers or 3) + (self.target_layers or 3)) / 6
        return target * chunked * layers


def experiment_specs(experiment: str) -> list[RunSpec]:
    """The configurations of one experiment (seed 4.3), over the four systems."""
    if experiment == "optimiser":
        return [RunSpec(h, t, optimiser=o) for h, t in SYSTEMS for o in OPTIMISERS]
    if experiment == "initialiser":
        return [RunSpec(h, t, initialiser=i) for h, t in SYSTEMS for i in INITIALISERS]
    if experiment == "architecture":
        layers = ARCHITECTURE_LAYERS
        return [RunSpec(h, t, hypernet_layers=a, target_layers=b) for h, t in SYSTEMS for a in layers for b in layers]
    raise ValueError(f"unknown experiment {experiment!r}; expected one of {EXPERIMENTS}")


def unique_specs(experiments: Iterable[str]) -> list[RunSpec]:
    """The configurations of several experiments, each once (experiment 2's Kaiming is experiment 1's Adam)."""
    seen: dict[str, RunSpec] = {}
    for experiment in experiments:
        for spec in experiment_specs(experiment):
            seen.setdefault(spec.id, spec)
    return list(seen.values())


# --------------------------------------------------------------------------- running


def prepare_run(
    spec: RunSpec, preset: str, dataset: str = "robottasks9", overrides: dict[str, Any] | None = None
) -> tuple[list[Task], ClfdConfig, int, str]:
    """The tasks, config, stride and ODE method of ``spec`` at ``preset`` on ``dataset``.

    ``overrides``: ``iterations``, ``lr``, ``stride``, ``method``, ``demos``, ``tasks`` replacing the preset's (None
    or empty: the preset's). Unknown tasks or demonstrations raise ValueError naming them.
    """
    from modec.clfd.data import load_tasks

    p = RUN_PRESETS[preset]
    o = dict(overrides or {})
    stride = int(o.pop("stride", None) or p.stride)
    method = str(o.pop("method", None) or p.method)
    demos = o.pop("demos", None)
    names = o.pop("tasks", None)
    train = {k: v for k, v in o.items() if v is not None}
    tasks = load_tasks(dataset, names or None, stride=stride, demos=demos or None)
    config = run_config(
        preset,
        spec.hypernet,
        spec.target,
        optimiser=spec.optimiser,
        initialiser=spec.initialiser,
        hypernet_layers=spec.hypernet_layers,
        target_layers=spec.target_layers,
        state_dim=tasks[0].state_dim,
        **train,
    )
    return tasks, config, stride, method


def train_spec(
    spec: RunSpec,
    *,
    preset: str,
    seeds: Sequence[int],
    out: Path,
    dataset: str = "robottasks9",
    threads: int = 1,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``spec`` with every seed (one ensemble) on the dataset in its order and write ``out/<id>.json``.

    ``overrides``: ``iterations``, ``lr``, ``stride``, ``method``, ``demos``, ``tasks`` replacing the preset's.
    Returns the record written: spec, preset, settings used, wall seconds, and one :meth:`ClfdResult.to_dict` per
    seed.
    """
    import torch

    from modec.clfd.training import train_continual_seeds
    from modec.files import write_json_atomic

    torch.set_num_threads(threads)
    tasks, config, stride, method = prepare_run(spec, preset, dataset, overrides)
    started = time.perf_counter()
    results = train_continual_seeds(tasks, config, seeds=list(seeds), method=method)
    record = {
        "spec": asdict(spec),
        "id": spec.id,
        "preset": preset,
        "dataset": dataset,
        "stride": stride,
        "method": method,
        "demos": list(tasks[0].demos),
        "wall_s": time.perf_counter() - started,
        "results": [r.to_dict() for r in results],
    }
    write_json_atomic(out / f"{spec.id}.json", record)
    return record


# --------------------------------------------------------------------------- aggregation


def _tensor(values: Any) -> Array:
    """A JSON error tensor back to floats: null -> NaN, "inf" -> +inf."""

    def conv(x: Any) -> Any:
        if isinstance(x, list):
            return [conv(v) for v in x]
        if x is None:
            return math.nan
        if x == "inf":
            return math.inf
        return float(x)

    return np.asarray(conv(values), dtype=np.float64)


@dataclass
class SpecRuns:
    """One configuration's seeds, read back from its JSON record."""

    spec: RunSpec
    record: dict[str, Any]

    @property
    def results(self) -> list[dict[str, Any]]:
        return self.record["results"]

    def dtw(self) -> Array:
        """(seeds, n, n, demos)."""
        return np.stack([_tensor(r["dtw_errors"]) for r in self.results])

    def quaternion(self) -> Array | None:
        if self.results[0]["quaternion_errors"] is None:
            return None
        return np.stack([_tensor(r["quaternion_errors"]) for r in self.results])

    def thresholds(self) -> Array:
        return np.asarray(self.results[0]["threshold"], dtype=np.float64)

    def complete(self) -> bool:
        return all(not r["stopped"] for r in self.results)

    def criteria(self) -> dict[str, float]:
        """ACC, REM, MS, TE averaged over the seeds, from each seed's stored :meth:`ClfdResult.summary` (FS, SSS
        and the aggregates are added per table)."""
        if any(r["summary"] is None for r in self.results):
            raise ValueError(f"{self.spec.id}: the CL criteria need at least 2 trained tasks")
        return {k: float(np.mean([r["summary"][k] for r in self.results])) for k in ("ACC", "REM", "MS", "TE")}

    def criteria_intervals(self) -> dict[str, tuple[float, float]]:
        """ACC, REM, MS, TE: the 95% bootstrap interval over the seeds of each one's mean (the
        statistics of ``modec study``, :func:`modec.stats.mean_over_runs`)."""
        from modec.stats import mean_over_runs

        self.criteria()  # the same check: every seed trained at least 2 tasks
        intervals = {}
        for k in ("ACC", "REM", "MS", "TE"):
            e = mean_over_runs(np.array([[r["summary"][k]] for r in self.results], dtype=np.float64))
            intervals[k] = (round(e.lo, 6), round(e.hi, 6))
        return intervals

    def final_size(self) -> int:
        return int(self.results[0]["model_sizes"][-1])

    def first_task_error(self) -> float:
        """Median over seeds and demonstrations of task 1's DTW error right after task 1."""
        return float(np.median(self.dtw()[:, 0, 0, :]))

    def final_errors(self, quaternion: bool = False) -> Array:
        """All errors after the last task (every task, demonstration, seed), flattened."""
        e = self.quaternion() if quaternion else self.dtw()
        if e is None:
            return np.zeros(0)
        return e[:, -1].reshape(-1)

    def curve(self, quaternion: bool = False) -> tuple[Array, Array, Array]:
        """Per task m: median, lower and upper quartile of the errors of tasks <= m after task m (pooled)."""
        e = self.quaternion() if quaternion else self.dtw()
        if e is None:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        n = e.shape[1]
        med, lo, hi = (np.zeros(n) for _ in range(3))
        for m in range(n):
            values = e[:, m, : m + 1, :].reshape(-1)
            values = np.where(np.isposinf(values), np.nan, values)  # a diverged rollout has no place on a plot
            med[m], lo[m], hi[m] = (
                np.nanpercentile(values, [50, 25, 75]) if np.any(np.isfinite(values)) else [np.nan] * 3
            )
        return med, lo, hi


def load_runs(folder: Path) -> dict[str, SpecRuns]:
    """Every ``<id>.json`` record in ``folder``, by configuration id."""
    runs: dict[str, SpecRuns] = {}
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        runs[record["id"]] = SpecRuns(RunSpec(**record["spec"]), record)
    return runs


def table_rows(pair: Mapping[HypernetKind, SpecRuns]) -> dict[str, dict[str, float]]:
    """Appendix B rows ``{"HN": {...}, "CHN": {...}}`` of one table (one target and one variant)."""
    kinds = [k for k in HYPERNETS if k in pair]
    fs = final_model_size([pair[k].final_size() for k in kinds]) if len(kinds) > 1 else np.zeros(len(kinds))
    rows = {}
    for k, f in zip(kinds, fs, strict=True):
        row = pair[k].criteria()
        row["FS"] = float(f)
        row["SSS"] = 1.0  # hypernetworks store no samples
        values = [row[c] for c in ("ACC", "REM", "MS", "TE", "FS", "SSS")]
        row["CL_sco"] = cl_score(values)
        row["CL_stab"] = cl_stability(values)
        rows[k.upper()] = {c: row[c] for c in CRITERIA}
    return rows


def _variant(spec: RunSpec, experiment: str) -> str:
    return spec.optimiser if experiment == "optimiser" else spec.initialiser


def gate(runs: dict[str, SpecRuns]) -> dict[str, dict[str, Any]]:
    """Per system: Adam's (Kaiming, 3 layers) first-task DTW error against task 1's threshold."""
    out = {}
    for h, t in SYSTEMS:
        spec = RunSpec(h, t)
        if spec.id not in runs:
            continue
        r = runs[spec.id]
        error, threshold = r.first_task_error(), float(r.thresholds()[0])
        out[spec.system] = {"first_task_dtw": error, "threshold": threshold, "counts": error <= threshold}
    return out


# --------------------------------------------------------------------------- plots


def _plt():  # noqa: ANN202
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def line_plot(runs: dict[str, SpecRuns], experiment: str, target: TargetKind, path: Path) -> Path | None:
    """Fig. 5.1a / 5.2a / 5.4a / 5.5a: DTW (top) and quaternion (bottom) error against the task, HN and CHN."""
    variants = OPTIMISERS if experiment == "optimiser" else INITIALISERS
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True, squeeze=False)
    drawn = False
    for col, h in enumerate(HYPERNETS):
        for v in variants:
            spec = RunSpec(h, target, optimiser=v) if experiment == "optimiser" else RunSpec(h, target, initialiser=v)
            if spec.id not in runs:
                continue
            for row, quat in enumerate((False, True)):
                med, lo, hi = runs[spec.id].curve(quaternion=quat)
                if med.size == 0:
                    continue
                x = np.arange(1, med.size + 1)
                ax = axes[row][col]
                (line,) = ax.plot(x, med, marker="o", label=LABELS[v])
                ax.fill_between(x, lo, hi, alpha=0.2, color=line.get_color())
                drawn = True
        axes[0][col].set_title(f"{h.upper()} + {TARGET_LABELS[target]}")
        axes[0][col].set_ylabel("DTW error (position units)")
        axes[1][col].set_ylabel("quaternion error (rad)")
        axes[1][col].set_xlabel("task trained (errors of every task seen so far)")
        axes[0][col].set_yscale("log")
        axes[1][col].set_yscale("log")
        axes[1][col].xaxis.set_major_locator(MaxNLocator(integer=True))
        axes[0][col].legend()
    if not drawn:
        plt.close(fig)
        return None
    fig.suptitle(f"{experiment}: median and quartiles over seeds, seen tasks and demonstrations")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def heatmaps(runs: dict[str, SpecRuns], target: TargetKind, path: Path) -> Path | None:
    """Fig. 5.7 / 5.8: median final DTW error per (hypernetwork layers, target layers); inner square ~ IQR."""
    plt = _plt()
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle

    layers = ARCHITECTURE_LAYERS
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), squeeze=False)
    drawn = False
    for col, h in enumerate(HYPERNETS):
        med = np.full((len(layers), len(layers)), np.nan)
        iqr = np.full_like(med, np.nan)
        for i, b in enumerate(layers):  # rows: target layers
            for j, a in enumerate(layers):  # columns: hypernetwork layers
                spec = RunSpec(h, target, hypernet_layers=a, target_layers=b)
                if spec.id in runs:
                    e = runs[spec.id].final_errors()
                    e = e[np.isfinite(e)]
                    if e.size:
                        q1, q2, q3 = np.percentile(e, [25, 50, 75])
                        med[i, j], iqr[i, j] = q2, q3 - q1
        ax = axes[0][col]
        if np.all(np.isnan(med)):
            ax.set_visible(False)
            continue
        drawn = True
        im = ax.imshow(med, cmap="viridis_r", origin="lower", norm=LogNorm())
        fig.colorbar(im, ax=ax, label="median DTW error")
        top = np.nanmax(iqr)
        for i in range(len(layers)):
            for j in range(len(layers)):
                if np.isnan(med[i, j]):
                    continue
                side = 0.8 * iqr[i, j] / top if top > 0 else 0.0
                ax.add_patch(Rectangle((j - side / 2, i - side / 2), side, side, fill=False, ec="white", lw=1))
                label = f"{med[i, j]:.0f}" if med[i, j] >= 10 else f"{med[i, j]:.1f}"
                box = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.8}
                ax.text(j, i - 0.45, label, ha="center", va="bottom", color="black", fontsize=8, bbox=box)
        bi, bj = np.unravel_index(np.nanargmin(med), med.shape)
        ax.add_patch(Rectangle((bj - 0.5, bi - 0.5), 1, 1, fill=False, ec="red", lw=2.5))
        ax.set_xticks(range(len(layers)), [str(x) for x in layers])
        ax.set_yticks(range(len(layers)), [str(x) for x in layers])
        ax.set_xlabel("hypernetwork layers")
        ax.set_ylabel(f"{TARGET_LABELS[target]} layers")
        ax.set_title(f"{h.upper()} + {TARGET_LABELS[target]} (white square: IQR, red: lowest median)")
    if not drawn:
        plt.close(fig)
        return None
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- report


def _fmt(x: float) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.6f}"


def _median_iqr(values: Array) -> str:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return "-"
    q1, q2, q3 = np.percentile(v, [25, 50, 75])
    diverged = values.size - v.size
    note = f" ({diverged} diverged)" if diverged else ""
    return f"{q2:.2f} [{q1:.2f}, {q3:.2f}]{note}"


def build_report(folder: Path, experiments: Sequence[str], out: Path) -> dict[str, Any]:
    """Tables (markdown and JSON) and PNGs of every experiment whose runs are in ``folder``; returns report.json."""
    runs = load_runs(folder)
    out.mkdir(parents=True, exist_ok=True)
    gates = gate(runs)
    lines = ["# CLfD sweeps (seed 001, experiments 1-3)", ""]
    any_record = next(iter(runs.values()), None)
    if any_record is not None:
        rec = any_record.record
        lines += [
            f"Preset `{rec['preset']}`, dataset {rec['dataset']}, stride {rec['stride']} "
            f"({any_record.results[0]['eval_points']} points per trajectory), solver {rec['method']}, "
            f"{len(any_record.results)} seeds, iterations per task {any_record.results[0]['iterations'][0]}.",
            "",
        ]
    lines += ["## Gate: Adam (Kaiming, 3 layers) must learn the first task", ""]
    lines += ["| system | task 1 DTW error (median) | threshold | counts |", "|---|---|---|---|"]
    for system, g in gates.items():
        lines.append(
            f"| {system} | {g['first_task_dtw']:.2f} | {g['threshold']:.2f} | {'yes' if g['counts'] else 'NO'} |"
        )
    lines.append("")
    report: dict[str, Any] = {"gate": gates, "experiments": {}, "images": []}
    for experiment in experiments:
        exp: dict[str, Any] = {}
        lines += [f"## Experiment: {experiment}", ""]
        for target in TARGETS:
            if experiment in ("optimiser", "initialiser"):
                variants = OPTIMISERS if experiment == "optimiser" else INITIALISERS
                for v in variants:
                    pair: dict[HypernetKind, SpecRuns] = {}
                    for h in HYPERNETS:
                        if experiment == "optimiser":
                            spec = RunSpec(h, target, optimiser=v)
                        else:
                            spec = RunSpec(h, target, initialiser=v)
                        if spec.id in runs:
                            pair[h] = runs[spec.id]
                    if not pair:
                        continue
                    rows = table_rows(pair)
                    intervals = {h.upper(): r.criteria_intervals() for h, r in pair.items()}
                    exp[f"{target}-{v}"] = {
                        "criteria": rows,
                        "criteria_ci": intervals,
                        "final_dtw": {h.upper(): _median_iqr(r.final_errors()) for h, r in pair.items()},
                        "final_quaternion": {h.upper(): _median_iqr(r.final_errors(True)) for h, r in pair.items()},
                    }
                    lines += [f"### {experiment.capitalize()}: {TARGET_LABELS[target]} {LABELS[v]}", ""]
                    lines += ["| MET | " + " | ".join(CRITERIA) + " | DTW after task 9, median [IQR] | quat. error |"]
                    lines += ["|---" * (len(CRITERIA) + 3) + "|"]
                    for h, r in pair.items():
                        counted = gates.get(f"{h}-{target}", {}).get("counts", False)
                        name = h.upper() + ("" if counted else " (not counted)")
                        values = " | ".join(_fmt(rows[h.upper()][c]) for c in CRITERIA)
                        errors = f"{_median_iqr(r.final_errors())} | {_median_iqr(r.final_errors(True))}"
                        lines.append(f"| {name} | {values} | {errors} |")
                    lines.append("")
                    seeds = len(next(iter(pair.values())).results)
                    spans = "; ".join(
                        f"{h} " + ", ".join(f"{c} [{lo:.3f}, {hi:.3f}]" for c, (lo, hi) in ci.items())
                        for h, ci in intervals.items()
                    )
                    lines += [f"95% intervals over the {seeds} seeds (bootstrap, as `modec study`): {spans}.", ""]
                png = line_plot(runs, experiment, target, out / f"{experiment}_{target}.png")
                if png is not None:
                    report["images"].append(png.name)
                    lines += [f"![{experiment} {target}]({png.name})", ""]
            else:
                cells: dict[str, Any] = {}
                lines += [
                    f"### Architecture: {TARGET_LABELS[target]} (median DTW after task 9 [IQR]; rows target layers)",
                    "",
                ]
                for h in HYPERNETS:
                    header = (
                        "| " + h.upper() + " target \\ hypernet | " + " | ".join(str(a) for a in ARCHITECTURE_LAYERS)
                    )
                    table = [header + " |", "|---" * (len(ARCHITECTURE_LAYERS) + 1) + "|"]
                    for b in ARCHITECTURE_LAYERS:
                        row = []
                        for a in ARCHITECTURE_LAYERS:
                            spec = RunSpec(h, target, hypernet_layers=a, target_layers=b)
                            if spec.id in runs:
                                text = _median_iqr(runs[spec.id].final_errors())
                                acc = runs[spec.id].criteria()["ACC"]
                                cells[spec.id] = {"final_dtw": text, "ACC": acc}
                                row.append(f"{text}, ACC {acc:.2f}")
                            else:
                                row.append("-")
                        table.append(f"| {b} | " + " | ".join(row) + " |")
                    lines += [*table, ""]
                exp[target] = cells
                png = heatmaps(runs, target, out / f"architecture_{target}.png")
                if png is not None:
                    report["images"].append(png.name)
                    lines += [f"![architecture {target}]({png.name})", ""]
        report["experiments"][experiment] = exp
    walls = [r.record["wall_s"] for r in runs.values()]
    report["runs"] = len(runs)
    report["train_wall_s"] = float(np.sum(walls)) if walls else 0.0
    (out / "report.md").write_text("\n".join(lines) + "\n")
    (out / "report.json").write_text(json.dumps(report, indent=2, allow_nan=False, default=str))
    return report
