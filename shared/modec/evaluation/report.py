"""What evaluation actors recorded, as the files a person reads: eval.json, eval.md and PNG plots.

A record is one (cell, evaluation seed): its episodes (task, variation index, goal position,
success, steps) and its step figures. Rows of eval.json are one per (run, device, constraint),
over that cell's seeds. Success is Meta-World's ``info["success"]`` at any step of an episode (an
episode stops at its first success, so ``steps`` of a successful one is its steps to success); a
cell's success is the share of its episodes that succeeded, with its Wilson interval and its
number of episodes, and so is each task's within it. Means over a run's cells and over several
runs of one policy carry stratified-bootstrap intervals (:mod:`modec.stats`).

A step is *feasible* when its constraint leaves room for the policy's smallest executable network
on that device (nominal cost); misses of infeasible steps are reported apart, since no network
could meet them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modec.emulation.devices import COMPONENTS
from modec.evaluation.grid import constraint_order
from modec.files import write_json_atomic
from modec.stats import (
    BOOTSTRAP_REPS,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    Estimate,
    mean_over_cells,
    mean_over_runs,
    proportion,
)

STATISTICS = {
    "confidence": CONFIDENCE,
    "cell": "Wilson score interval of the cell's episodes",
    "mean_over_cells": "stratified bootstrap, percentile: each cell's episodes resampled within the cell",
    "mean_over_runs": "stratified bootstrap, percentile: runs resampled within each cell",
    "bootstrap_reps": BOOTSTRAP_REPS,
    "bootstrap_seed": BOOTSTRAP_SEED,
}
"""How every interval of eval.json was made (its ``statistics``)."""


def _label(row: Mapping[str, Any]) -> str:
    return f"{row['policy']} ({row['run']})"


def aggregate(run: str, policy: str, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Rows of eval.json from one run's per-(cell, seed) records, grouped by (device, constraint)."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["device"], r["constraint"]), []).append(r)
    rows = []
    for (device, constraint), recs in groups.items():
        recs = sorted(recs, key=lambda r: r["seed"])
        episodes = [{"seed": r["seed"], **e} for r in recs for e in r["episodes"]]
        cell = proportion([e["success"] for e in episodes])
        per_seed = [np.mean([e["success"] for e in r["episodes"]]) if r["episodes"] else 0.0 for r in recs]
        to_success = [e["steps"] for e in episodes if e["success"]]
        steps = sum(r["steps"] for r in recs)
        feasible = sum(r["feasible_steps"] for r in recs)
        latency = np.concatenate([np.asarray(r["latency_ms"], dtype=np.float64) for r in recs])
        components = {c: round(sum(r["components_ms_sum"][c] for r in recs) / max(steps, 1), 4) for c in COMPONENTS}
        rows.append(
            {
                "policy": policy,
                "run": run,
                "device": device,
                "constraint": constraint,
                "seeds": len(recs),
                "episodes": cell.n,
                "successes": int(sum(bool(e["success"]) for e in episodes)),
                "success_mean": round(cell.value, 4),
                "success_lo": round(cell.lo, 4),
                "success_hi": round(cell.hi, 4),
                "success_std": round(float(np.std(per_seed)), 4),
                "steps_to_success_mean": round(float(np.mean(to_success)), 1) if to_success else None,
                "miss_rate": round(sum(r["misses"] for r in recs) / max(steps, 1), 4),
                "miss_rate_feasible": round(sum(r["feasible_misses"] for r in recs) / max(feasible, 1), 4),
                "infeasible_share": round(1 - feasible / max(steps, 1), 4),
                "executed_fraction": round(sum(r["executed_fraction_sum"] for r in recs) / max(steps, 1), 4),
                "latency_ms": {
                    "p50": round(float(np.percentile(latency, 50)), 4) if len(latency) else 0.0,
                    "p95": round(float(np.percentile(latency, 95)), 4) if len(latency) else 0.0,
                },
                "components_ms": components,
                "smallest_network_ms": recs[0]["smallest_network_ms"],
                "success_by_task": _by_task(episodes),
                "goals": episodes,
            }
        )
    return rows


def _outcomes(row: Mapping[str, Any], task: str | None = None) -> list[bool]:
    return [bool(e["success"]) for e in row["goals"] if task is None or e["task"] == task]


def _by_task(episodes: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Success per task over a cell's episodes, each with its Wilson interval and n."""
    tasks = list(dict.fromkeys(e["task"] for e in episodes))
    return {t: proportion([e["success"] for e in episodes if e["task"] == t]).as_dict() for t in tasks}


def summarize(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Means over each run's cells (overall and per task) and over the runs of each policy.

    ``runs``: one entry per run, its mean over its cells with a bootstrap interval (episodes
    resampled within cells) and the same per task. ``policies``: one entry per policy with two or
    more runs, the mean over runs of their success in the cells every one of them has, with a
    bootstrap interval (runs resampled within cells); ``n`` is the runs.
    """
    runs = []
    for label in dict.fromkeys(_label(r) for r in rows):
        mine = [r for r in rows if _label(r) == label]
        tasks = list(dict.fromkeys(t for r in mine for t in r["success_by_task"]))
        runs.append(
            {
                "policy": mine[0]["policy"],
                "run": mine[0]["run"],
                "cells": len(mine),
                **mean_over_cells([_outcomes(r) for r in mine]).as_dict(),
                "success_by_task": {
                    t: mean_over_cells([_outcomes(r, t) for r in mine if t in r["success_by_task"]]).as_dict()
                    for t in tasks
                },
            }
        )
    policies = []
    for policy in dict.fromkeys(r["policy"] for r in rows):
        names = list(dict.fromkeys(r["run"] for r in rows if r["policy"] == policy))
        if len(names) < 2:
            continue
        by = {(r["run"], r["device"], r["constraint"]): r["success_mean"] for r in rows if r["policy"] == policy}
        cells = [
            (d, c)
            for d, c in dict.fromkeys((r["device"], r["constraint"]) for r in rows if r["policy"] == policy)
            if all((n, d, c) in by for n in names)
        ]
        if not cells:
            continue
        estimate = mean_over_runs([[by[(n, d, c)] for d, c in cells] for n in names])
        policies.append({"policy": policy, "cells": len(cells), **estimate.as_dict(count="runs"), "run_names": names})
    return {"runs": runs, "policies": policies}


def _section(title: str, columns: Sequence[str]) -> list[str]:
    """A markdown section's heading and its table's header."""
    return ["", f"## {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _figure(entry: Mapping[str, Any], count: str = "episodes") -> str:
    return Estimate(entry["success"], entry["success_lo"], entry["success_hi"], entry[count]).text()


def markdown(rows: Sequence[Mapping[str, Any]], summary: Mapping[str, Any] | None = None) -> str:
    """Table A.13's shape (success [95% interval] (episodes), misses, latency per device and
    constraint), Table A.12's (per-component ms and share of the total, per constraint, on Orin),
    success per task and mean over each run's grid, means over runs, and the goals evaluated."""
    summary = summary if summary is not None else summarize(rows)
    policies = list(dict.fromkeys(_label(r) for r in rows))
    index = {(r["device"], r["constraint"], _label(r)): r for r in rows}
    cells = sorted({(r["device"], r["constraint"]) for r in rows}, key=lambda dc: (dc[0], constraint_order(dc[1])))
    lines = [
        "# Evaluation",
        "",
        " ".join(
            (
                "Success is Meta-World's info['success'] at any step of an episode (an episode stops at its first",
                "success); every figure reads 'success [95% interval] (episodes)'. A cell's interval is Wilson's; a",
                f"mean over a run's cells is bootstrapped ({BOOTSTRAP_REPS} stratified resamples of each cell's",
                f"episodes, seed {BOOTSTRAP_SEED}; over one cell, Wilson's), a mean over runs likewise with runs",
                "resampled within cells. Every cell of a run runs the same goals (see 'Goals'), so its cells compare",
                "on equal terms, and its episodes of one goal in different cells are not independent draws. A",
                "bootstrap of a figure whose every episode failed (or succeeded) is that figure alone: read the",
                "cells' Wilson intervals then. Misses: share of all steps; 'feasible' counts only steps whose",
                "constraint leaves room for the policy's smallest executable network (infeasible: share of steps",
                "that no network could meet).",
            )
        ),
        "",
        "## Success, misses and latency per device and constraint (Table A.13's shape)",
        "",
        "| device | constraint | " + " | ".join(policies) + " |",
        "|---|---|" + "---|" * len(policies),
    ]
    for device, constraint in cells:
        entries = []
        for p in policies:
            r = index.get((device, constraint, p))
            if r is None:
                entries.append("")
                continue
            entries.append(
                f"{Estimate(r['success_mean'], r['success_lo'], r['success_hi'], r['episodes']).text()} success; "
                f"miss {100 * r['miss_rate']:.1f}% (feasible {100 * r['miss_rate_feasible']:.1f}%, "
                f"infeasible {100 * r['infeasible_share']:.0f}%); executed {r['executed_fraction']:.2f}; "
                f"latency {r['latency_ms']['p50']:.2f} / {r['latency_ms']['p95']:.2f} ms"
            )
        lines.append(f"| {device} | {constraint} | " + " | ".join(entries) + " |")
    orin_fixed = [(d, c) for d, c in cells if d == "orin" and c.startswith("fixed:")]
    if orin_fixed:
        lines += _section(
            "Inference time per component on Orin (Table A.12's shape)", ["policy", "constraint", *COMPONENTS, "total"]
        )
        for p in policies:
            for device, constraint in orin_fixed:
                r = index.get((device, constraint, p))
                if r is None:
                    continue
                total = sum(r["components_ms"].values()) or 1.0
                parts = [
                    f"{r['components_ms'][c]:.2f} ms ({100 * r['components_ms'][c] / total:.1f}%)" for c in COMPONENTS
                ]
                lines.append(f"| {p} | {constraint} | " + " | ".join(parts) + f" | {total:.2f} ms |")
    runs = {f"{e['policy']} ({e['run']})": e for e in summary["runs"]}
    tasks = list(dict.fromkeys(t for e in summary["runs"] for t in e["success_by_task"]))
    if tasks:
        lines += _section("Success per task, mean over every cell of the grid", ["task", *policies])
        for task in tasks:
            entries = [
                _figure(runs[p]["success_by_task"][task]) if task in runs[p]["success_by_task"] else ""
                for p in policies
            ]
            lines.append(f"| {task} | " + " | ".join(entries) + " |")
        lines.append("| mean over cells | " + " | ".join(_figure(runs[p]) for p in policies) + " |")
    if summary["policies"]:
        lines += _section(
            "Mean over training runs (n = runs)", ["policy", "cells", "success [95% interval] (runs)", "runs"]
        )
        for e in summary["policies"]:
            lines.append(f"| {e['policy']} | {e['cells']} | {_figure(e, 'runs')} | {', '.join(e['run_names'])} |")
    lines += _goals(rows)
    return "\n".join(lines) + "\n"


def _goals(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Per run, evaluation seed and task: the variation indices evaluated, in order."""
    lines = _section(
        "Goals (Meta-World variation indices, the same in every cell of a run)", ["run", "seed", "task", "variations"]
    )
    seen = set()
    for r in rows:
        if r["run"] in seen:
            continue
        seen.add(r["run"])
        by: dict[tuple[int, str], list[str]] = {}
        for e in r["goals"]:
            by.setdefault((e["seed"], e["task"]), []).append(str(e["variation"]))
        for (seed, task), variations in by.items():
            lines.append(f"| {r['run']} | {seed} | {task} | {', '.join(variations)} |")
    return lines


def save_against_constraint(fig: Any, ax: Any, specs: Sequence[str], ylabel: str, title: str, path: Path) -> Path:
    """Finish a plot whose x axis is the constraint specs (ticks, labels, grid, legend) and write it to ``path``."""
    import matplotlib.pyplot as plt

    ax.set_xticks(range(len(specs)), specs, rotation=30, ha="right")
    ax.set_xlabel("constraint (budget spec)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plots(rows: Sequence[Mapping[str, Any]], out: Path) -> list[Path]:
    """success_<device>.png (with each cell's Wilson interval), misses_<device>.png (against
    constraint, a line per policy) and latency_components.png (stacked per constraint, per policy,
    on the first device)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    policies = list(dict.fromkeys(_label(r) for r in rows))
    for device in sorted({r["device"] for r in rows}):
        specs = sorted({r["constraint"] for r in rows if r["device"] == device}, key=constraint_order)
        for metric, label, name in (
            ("success_mean", "success rate (95% Wilson interval)", "success"),
            ("miss_rate", "deadline-miss rate (all steps)", "misses"),
        ):
            fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(specs) + 2), 4))
            for p in policies:
                by = {r["constraint"]: r for r in rows if r["device"] == device and _label(r) == p}
                xs = [i for i, s in enumerate(specs) if s in by]
                ys = [by[specs[i]][metric] for i in xs]
                err, legend = None, p
                if metric == "success_mean":
                    err = [
                        [by[specs[i]]["success_mean"] - by[specs[i]]["success_lo"] for i in xs],
                        [by[specs[i]]["success_hi"] - by[specs[i]]["success_mean"] for i in xs],
                    ]
                    n = sorted({by[specs[i]]["episodes"] for i in xs})
                    legend = f"{p}, n = {'/'.join(str(v) for v in n)}"
                ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=legend)
            ax.set_ylim(-0.02, 1.02)
            title = f"{device}: {label.split(' (')[0]} against the constraint"
            written.append(save_against_constraint(fig, ax, specs, label, title, out / f"{name}_{device}.png"))
    device = "orin" if any(r["device"] == "orin" for r in rows) else rows[0]["device"]
    specs = sorted({r["constraint"] for r in rows if r["device"] == device}, key=constraint_order)
    fig, axes = plt.subplots(1, len(policies), figsize=(max(6, 0.8 * len(specs) + 2) * len(policies), 4), squeeze=False)
    colors = {"encoder": "#9467bd", "selection": "#ff7f0e", "adapter": "#17becf", "base": "#1f77b4"}
    for ax, p in zip(axes[0], policies, strict=True):
        by = {r["constraint"]: r for r in rows if r["device"] == device and _label(r) == p}
        bottom = np.zeros(len(specs))
        for c in COMPONENTS:
            values = np.array([by[s]["components_ms"][c] if s in by else 0.0 for s in specs])
            ax.bar(range(len(specs)), values, bottom=bottom, label=f"{c} (ms)", color=colors[c])
            bottom += values
        ax.set_xticks(range(len(specs)), specs, rotation=30, ha="right")
        ax.set_ylabel("mean decision latency (ms)")
        ax.set_title(f"{p} on {device}: latency per component")
        ax.legend()
        ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path = out / "latency_components.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def write(out: Path, rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> list[Path]:
    """eval.json (``meta``, ``statistics``, ``summary`` and ``rows``), eval.md and the plots under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    write_json_atomic(out / "eval.json", {**meta, "statistics": STATISTICS, "summary": summary, "rows": list(rows)})
    (out / "eval.md").write_text(markdown(rows, summary))
    return [out / "eval.json", out / "eval.md", *plots(rows, out)]


__all__ = ["STATISTICS", "aggregate", "markdown", "plots", "summarize", "write"]
