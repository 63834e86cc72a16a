"""A study's statistics: several training runs of each policy, every run evaluated on one grid,
compared as Tables A.12 and A.13 compare them, with intervals over the training runs.

What comes in is each run's ``eval.json`` rows (:mod:`modec.evaluation.report`): one per (device,
constraint) cell, with the cell's success per task. A run's score in a cell is its success per
task there (runs x tasks), and every interval resamples training runs (:mod:`modec.stats`,
rliable underneath):

- per policy and cell: success as IQM and mean, miss rate (all and feasible steps), executed
  fraction, latency p50 / p95 and each component's share of the decision latency;
- retained success: a policy's success in a cell over its own success in the unconstrained cell
  (:data:`UNCONSTRAINED`), the runs paired;
- the probability that MoDeC's run beats a baseline's, per cell and over every constrained cell
  (rliable's probability of improvement, the (cell, task) pairs its strata);
- a verdict on each claim of the seed: *agrees* when the interval lies on the seed's side,
  *disagrees* when it lies on the other, *undecided* when it straddles (at this number of runs).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modec.emulation.devices import COMPONENTS
from modec.evaluation.grid import a13_rows, constraint_order
from modec.evaluation.report import save_against_constraint
from modec.stats import (
    BOOTSTRAP_REPS,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    Estimate,
    improvement_probability,
    iqm_over_runs,
    mean_over_runs,
    ratio_over_runs,
)

UNCONSTRAINED = "orin@fixed:1000"
"""The cell whose success every retained success is taken against: a deadline no network misses."""

MODEC = "modec"

A12_SHARE = {"fixed:8": 0.373, "fixed:10": 0.299, "fixed:12": 0.251, "fixed:14": 0.216, "fixed:16": 0.205}
"""Table A.12: module selection plus device adapter, as a share of MoDeC's decision latency on Orin."""

SHARE_TOLERANCE = 0.05
"""How far (in share of the decision) a measured share may sit from Table A.12's and still agree."""

STATISTICS = {
    "confidence": CONFIDENCE,
    "over_runs": "stratified bootstrap, percentile: training runs resampled within each task of the cell",
    "iqm": "rliable.metrics.aggregate_iqm over runs x tasks",
    "retained": "mean success in the cell / mean success in the unconstrained cell; runs resampled whole",
    "improvement": "rliable.metrics.probability_of_improvement (Mann-Whitney U per task, averaged); "
    "each policy's runs resampled independently",
    "bootstrap_reps": BOOTSTRAP_REPS,
    "bootstrap_seed": BOOTSTRAP_SEED,
}


def cell_name(row: Mapping[str, Any]) -> str:
    """``DEVICE@SPEC``: how a cell is named in the study (and in ``modec eval --constraints``)."""
    return f"{row['device']}@{row['constraint']}"


def _cell_order(name: str) -> tuple[int, int, tuple[int, float, str]]:
    """Orin, Xavier, Nano, host; fixed constraints, then the rest, by value; the unconstrained cell last."""
    device, _, spec = name.partition("@")
    devices = ("orin", "xavier", "nano", "host")
    return (name == UNCONSTRAINED, devices.index(device) if device in devices else len(devices), constraint_order(spec))


@dataclass(frozen=True)
class RunRows:
    """One training run's evaluation: its policy, seed and eval.json rows (one per cell)."""

    policy: str
    seed: int
    rows: Sequence[Mapping[str, Any]]

    @functools.cached_property
    def by_cell(self) -> dict[str, Mapping[str, Any]]:
        """The rows by cell name (built once)."""
        return {cell_name(r): r for r in self.rows}


def success_matrix(runs: Sequence[RunRows], cell: str, tasks: Sequence[str]) -> np.ndarray:
    """Runs x tasks: each run's success per task in ``cell``."""
    return np.array([[r.by_cell[cell]["success_by_task"][t]["success"] for t in tasks] for r in runs], dtype=float)


def _estimate(e: Estimate) -> dict[str, Any]:
    return e.interval("runs")


def _shares(row: Mapping[str, Any]) -> dict[str, float]:
    parts = {c: float(row["components_ms"].get(c, 0.0)) for c in COMPONENTS}
    total = sum(parts.values())
    return {c: (v / total if total > 0 else 0.0) for c, v in parts.items()}


def _verdict(e: Estimate, threshold: float) -> str:
    if e.lo > threshold:
        return "agrees"
    if e.hi < threshold:
        return "disagrees"
    return "undecided"


def analyse(runs: Sequence[RunRows], reps: int = BOOTSTRAP_REPS) -> dict[str, Any]:
    """Everything ``study.json`` holds: per policy its cells, retained success and aggregates; MoDeC
    against each baseline; the verdicts. Only cells every run has are compared. ``reps``: bootstrap
    resamples of every interval."""
    if not runs:
        raise ValueError("a study needs at least one evaluated run")
    policies = list(dict.fromkeys(r.policy for r in runs))
    by_policy = {p: sorted((r for r in runs if r.policy == p), key=lambda r: r.seed) for p in policies}
    cells = sorted(set.intersection(*(set(r.by_cell) for r in runs)), key=_cell_order)
    if not cells:
        raise ValueError("the runs' evaluations share no cell: evaluate them on one grid")
    first = runs[0].by_cell[cells[0]]
    tasks = list(first["success_by_task"])
    constrained = [c for c in cells if c != UNCONSTRAINED]
    report: dict[str, Any] = {"cells": cells, "tasks": tasks, "unconstrained": UNCONSTRAINED, "policies": {}}
    scores = {p: {c: success_matrix(by_policy[p], c, tasks) for c in cells} for p in policies}
    for policy in policies:
        own = by_policy[policy]
        entry: dict[str, Any] = {"seeds": [r.seed for r in own], "cells": {}}
        for cell in cells:
            rows = [r.by_cell[cell] for r in own]
            matrix = scores[policy][cell]
            shares = [_shares(row) for row in rows]
            figures: dict[str, Any] = {
                "mean": _estimate(mean_over_runs(matrix, reps)),
                "iqm": _estimate(iqm_over_runs(matrix, reps)),
                "miss_rate": float(np.mean([row["miss_rate"] for row in rows])),
                "miss_rate_feasible": float(np.mean([row["miss_rate_feasible"] for row in rows])),
                "miss_feasible": _estimate(
                    mean_over_runs(np.array([[row["miss_rate_feasible"]] for row in rows], dtype=float), reps)
                ),
                "executed_fraction": float(np.mean([row["executed_fraction"] for row in rows])),
                "latency_p50_ms": float(np.mean([row["latency_ms"]["p50"] for row in rows])),
                "latency_p95_ms": float(np.mean([row["latency_ms"]["p95"] for row in rows])),
                "component_share": {c: float(np.mean([s[c] for s in shares])) for c in COMPONENTS},
                "selection_adapter_share": _estimate(
                    mean_over_runs(np.array([[s["selection"] + s["adapter"]] for s in shares]), reps)
                ),
                "by_task": {t: float(matrix[:, i].mean()) for i, t in enumerate(tasks)},
            }
            if UNCONSTRAINED in cells and cell != UNCONSTRAINED and scores[policy][UNCONSTRAINED].mean() > 0:
                figures["retained"] = _estimate(ratio_over_runs(matrix, scores[policy][UNCONSTRAINED], reps))
            entry["cells"][cell] = figures
        if constrained:
            pooled = np.concatenate([scores[policy][c] for c in constrained], axis=1)
            entry["constrained"] = {
                "mean": _estimate(mean_over_runs(pooled, reps)),
                "iqm": _estimate(iqm_over_runs(pooled, reps)),
            }
            if UNCONSTRAINED in cells and scores[policy][UNCONSTRAINED].mean() > 0:  # else nothing to retain
                reference = np.tile(scores[policy][UNCONSTRAINED], (1, len(constrained)))
                entry["constrained"]["retained"] = _estimate(ratio_over_runs(pooled, reference, reps))
        report["policies"][policy] = entry
    report["improvement"] = improvement(scores, constrained, reps) if MODEC in scores else {}
    report["improvement_misses"] = misses_improvement(by_policy, constrained, reps) if MODEC in scores else {}
    report["claims"] = claims(report)
    return report


def improvement(
    scores: Mapping[str, Mapping[str, np.ndarray]], constrained: Sequence[str], reps: int = BOOTSTRAP_REPS
) -> dict[str, Any]:
    """P(MoDeC's run beats the baseline's), per cell and pooled over the constrained cells."""
    result: dict[str, Any] = {}
    for baseline in (p for p in scores if p != MODEC):
        per_cell = {
            c: _estimate(improvement_probability(scores[MODEC][c], scores[baseline][c], reps)) for c in scores[MODEC]
        }
        entry: dict[str, Any] = {"cells": per_cell}
        if constrained:
            x = np.concatenate([scores[MODEC][c] for c in constrained], axis=1)
            y = np.concatenate([scores[baseline][c] for c in constrained], axis=1)
            entry["constrained"] = _estimate(improvement_probability(x, y, reps))
        result[baseline] = entry
    return result


def misses_improvement(
    by_policy: Mapping[str, Sequence[RunRows]], constrained: Sequence[str], reps: int = BOOTSTRAP_REPS
) -> dict[str, Any]:
    """P(a MoDeC run meets more of the feasible steps than a baseline's run), over the constrained
    cells: each run scored per cell by 1 - its miss rate of the feasible steps (the cells take the
    place of rliable's tasks). Success alone cannot tell where a held action still solves the task."""
    if not constrained:
        return {}

    def met(runs: Sequence[RunRows]) -> np.ndarray:
        return np.array([[1.0 - float(r.by_cell[c]["miss_rate_feasible"]) for c in constrained] for r in runs])

    ours = met(by_policy[MODEC])
    return {
        baseline: {"constrained": _estimate(improvement_probability(ours, met(runs), reps))}
        for baseline, runs in by_policy.items()
        if baseline != MODEC
    }


def claims(report: Mapping[str, Any]) -> list[dict[str, Any]]:
    """One line per claim of the seed this study can test, each with its interval and verdict."""
    lines: list[dict[str, Any]] = []
    for baseline, entry in report.get("improvement", {}).items():
        if "constrained" in entry:
            e = entry["constrained"]
            estimate = Estimate(e["value"], e["lo"], e["hi"], e["runs"])
            lines.append(
                {
                    "key": f"modec>{baseline}",
                    "claim": f"MoDeC above {baseline} under constraints (P(MoDeC > {baseline}) > 0.5 over the "
                    "constrained cells)",
                    "figure": "probability of improvement",
                    **e,
                    "verdict": _verdict(estimate, 0.5),
                }
            )
        met = report.get("improvement_misses", {}).get(baseline, {}).get("constrained")
        if met is not None:
            estimate = Estimate(met["value"], met["lo"], met["hi"], met["runs"])
            lines.append(
                {
                    "key": f"modec-misses<{baseline}",
                    "claim": f"MoDeC misses fewer of the feasible steps than {baseline} under constraints "
                    f"(P(MoDeC meets more) > 0.5 over the constrained cells)",
                    "figure": "probability of improvement of 1 - feasible miss rate",
                    **met,
                    "verdict": _verdict(estimate, 0.5),
                }
            )
        if baseline == "dsnet":  # Table A.13 compares MoDeC with DS-Net row by row
            for cell, e in entry["cells"].items():
                device, _, spec = cell.partition("@")
                if spec in a13_rows(device) and device in ("orin", "xavier"):
                    estimate = Estimate(e["value"], e["lo"], e["hi"], e["runs"])
                    lines.append(
                        {
                            "key": f"modec>dsnet@{spec}",
                            "claim": f"MoDeC above DS-Net on Table A.13's {spec}",
                            "figure": "probability of improvement",
                            **e,
                            "verdict": _verdict(estimate, 0.5),
                        }
                    )
    modec = report["policies"].get(MODEC)
    if modec is not None:
        for spec, seed_share in A12_SHARE.items():
            cell = modec["cells"].get(f"orin@{spec}")
            if cell is None:
                continue
            e = cell["selection_adapter_share"]
            near = e["lo"] - SHARE_TOLERANCE <= seed_share <= e["hi"] + SHARE_TOLERANCE
            lines.append(
                {
                    "key": f"a12-share@{spec}",
                    "claim": f"selection plus adapter take {seed_share:.1%} of MoDeC's decision at {spec} on Orin "
                    f"(Table A.12; agrees within {SHARE_TOLERANCE:.0%} of the decision)",
                    "figure": "share of the decision latency",
                    **e,
                    "verdict": "agrees" if near else "disagrees",
                }
            )
    return lines


def _fmt(e: Mapping[str, Any]) -> str:
    return f"{100 * e['value']:.1f}% [{100 * e['lo']:.1f}, {100 * e['hi']:.1f}]"


def markdown(report: Mapping[str, Any], meta: Mapping[str, Any]) -> str:
    """study.md: the tables of A.12 and A.13's shape, retained success, MoDeC against each baseline,
    and the verdicts."""
    policies = list(report["policies"])
    cells = report["cells"]
    out = [
        f"# Study: {', '.join(policies)} x {meta.get('seeds', '?')} seeds",
        "",
        f"Every figure is over training runs: mean or IQM success and its {CONFIDENCE:.0%} stratified-bootstrap "
        f"interval (rliable, {BOOTSTRAP_REPS} resamples of the runs), each run scored by `modec eval` on "
        f"{meta.get('goals', '?')} goals per task. Retained: success over the policy's own in `{UNCONSTRAINED}`.",
        "",
        "## Mean over the constrained cells",
        "",
        "| policy | runs | mean success | IQM | retained |",
        "|---|---|---|---|---|",
    ]
    for p in policies:
        entry = report["policies"][p]
        agg = entry.get("constrained")
        if agg:
            retained = _fmt(agg["retained"]) if "retained" in agg else "-"
            out.append(f"| {p} | {len(entry['seeds'])} | {_fmt(agg['mean'])} | {_fmt(agg['iqm'])} | {retained} |")
    out += ["", "## Success per cell (mean [95% CI] over runs)", ""]
    out.append("| cell | " + " | ".join(policies) + " |")
    out.append("|" + "---|" * (len(policies) + 1))
    for cell in cells:
        out.append(
            f"| {cell} | " + " | ".join(_fmt(report["policies"][p]["cells"][cell]["mean"]) for p in policies) + " |"
        )
    out += ["", "## Retained success per cell", ""]
    out.append("| cell | " + " | ".join(policies) + " |")
    out.append("|" + "---|" * (len(policies) + 1))
    for cell in cells:
        if cell == UNCONSTRAINED:
            continue
        values = [report["policies"][p]["cells"][cell].get("retained") for p in policies]
        out.append(f"| {cell} | " + " | ".join(_fmt(v) if v else "-" for v in values) + " |")
    out += ["", "## Misses, execution and latency per cell (mean over runs)", ""]
    out.append("| cell | policy | IQM | miss (feasible) | executed | p50 / p95 ms | selection / adapter / base share |")
    out.append("|---|---|---|---|---|---|---|")
    for cell in cells:
        for p in policies:
            f = report["policies"][p]["cells"][cell]
            share = f["component_share"]
            out.append(
                f"| {cell} | {p} | {_fmt(f['iqm'])} | {f['miss_rate']:.1%} ({f['miss_rate_feasible']:.1%}) | "
                f"{f['executed_fraction']:.2f} | {f['latency_p50_ms']:.2f} / {f['latency_p95_ms']:.2f} | "
                f"{share['selection']:.0%} / {share['adapter']:.0%} / {share['base']:.0%} |"
            )
    if report.get("improvement"):
        baselines = list(report["improvement"])
        out += ["", "## P(MoDeC's run beats the baseline's) [95% CI]", ""]
        out.append("| cell | " + " | ".join(baselines) + " |")
        out.append("|" + "---|" * (len(baselines) + 1))
        for cell in cells:
            out.append(
                f"| {cell} | " + " | ".join(_fmt(report["improvement"][b]["cells"][cell]) for b in baselines) + " |"
            )
        if all("constrained" in report["improvement"][b] for b in baselines):
            out.append(
                "| **constrained cells** | "
                + " | ".join(_fmt(report["improvement"][b]["constrained"]) for b in baselines)
                + " |"
            )
    out += ["", "## The seed's claims", ""]
    if not report["claims"]:
        out.append("No claim of the seed can be tested without MoDeC and a baseline in the study.")
    for line in report["claims"]:
        out.append(f"- **{line['verdict']}**: {line['claim']}: {_fmt(line)} ({line['runs']} runs)")
    return "\n".join(out) + "\n"


def plots(report: Mapping[str, Any], out: Path) -> list[Path]:
    """study_success_<device>.png, study_retained_<device>.png and study_misses_<device>.png (a
    line per policy with its interval band, against the constraint; misses of the feasible steps)
    and study_tasks.png (policy x task heatmap over the constrained cells)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    written = []
    policies = list(report["policies"])
    devices = list(dict.fromkeys(c.partition("@")[0] for c in report["cells"]))
    for device in devices:
        cells = [c for c in report["cells"] if c.partition("@")[0] == device]
        for metric, label, name in (
            ("mean", "success", "success"),
            ("retained", "retained success", "retained"),
            ("miss_feasible", "misses of the feasible steps", "misses"),
        ):
            shown = [c for c in cells if all(metric in report["policies"][p]["cells"][c] for p in policies)]
            if not shown:
                continue
            fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(shown) + 2), 4))
            xs = np.arange(len(shown))
            for p in policies:
                values = [report["policies"][p]["cells"][c][metric] for c in shown]
                runs = len(report["policies"][p]["seeds"])
                ax.plot(xs, [v["value"] for v in values], marker="o", label=f"{p} ({runs} runs)")
                ax.fill_between(xs, [v["lo"] for v in values], [v["hi"] for v in values], alpha=0.2)
            if metric == "miss_feasible":  # a few percent: the axis from 0 to a little above the highest
                ax.set_ylim(
                    0,
                    max(
                        0.05,
                        1.15 * max(report["policies"][p]["cells"][c][metric]["hi"] for p in policies for c in shown),
                    ),
                )
                ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter(1.0))
            else:
                ax.set_ylim(-0.02, 1.05 if metric == "mean" else max(1.05, ax.get_ylim()[1]))
            specs = [c.partition("@")[2] for c in shown]
            title, path = f"{device}: {label} against the constraint", out / f"study_{name}_{device}.png"
            written.append(save_against_constraint(fig, ax, specs, f"{label} (95% CI over runs)", title, path))
    constrained = [c for c in report["cells"] if c != UNCONSTRAINED] or list(report["cells"])
    tasks = report["tasks"]
    grid = np.array(
        [
            [np.mean([report["policies"][p]["cells"][c]["by_task"][t] for c in constrained]) for t in tasks]
            for p in policies
        ]
    )
    fig, ax = plt.subplots(figsize=(max(7.0, 1.0 * len(tasks) + 2), 0.6 * len(policies) + 2))
    image = ax.imshow(grid, vmin=0, vmax=1, cmap="viridis", aspect="auto")
    for i in range(len(policies)):
        for j in range(len(tasks)):
            ax.text(
                j, i, f"{grid[i, j]:.0%}", ha="center", va="center", color="w" if grid[i, j] < 0.6 else "k", fontsize=8
            )
    ax.set_xticks(range(len(tasks)), tasks, rotation=40, ha="right")
    ax.set_yticks(range(len(policies)), policies)
    ax.set_title("success per task (mean over runs and constrained cells)")
    fig.colorbar(image, ax=ax)
    fig.tight_layout()
    path = out / "study_tasks.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


__all__ = ["A12_SHARE", "STATISTICS", "UNCONSTRAINED", "RunRows", "analyse", "cell_name", "markdown", "plots"]
