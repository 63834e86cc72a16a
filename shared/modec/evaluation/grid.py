"""Evaluation on a grid of devices x constraint specs x seeds: the grid, the aggregation of what
evaluation actors recorded, and the files a person reads (eval.json, eval.md, PNG plots).

A cell is (run, device, constraint spec); each seed of a cell runs ``episodes`` deterministic
episodes. Success is Meta-World's ``info["success"]`` at any step of an episode; a seed's success
is the share of its episodes that succeeded, and ``success_std`` is over seeds. A step is
*feasible* when its constraint leaves room for the policy's smallest executable network on that
device (nominal cost); misses of infeasible steps are reported apart, since no network could meet
them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from modec.emulation.budget import DEFAULT_PRESET_BY_DEVICE, PRESETS
from modec.emulation.devices import COMPONENTS
from modec.files import write_json_atomic

A12_FIXED = ("fixed:8", "fixed:10", "fixed:12", "fixed:14", "fixed:16")
"""Table A.12's constraints (Orin)."""


def a13_rows(device: str) -> tuple[str, ...]:
    """Table A.13's rows for ``device`` (Nano: the Xavier rows x2; host: fractions of its full latency)."""
    return tuple(name for name in PRESETS if name.startswith(f"{device}-"))


DEFAULT_GRID: Mapping[str, tuple[str, ...]] = {
    "orin": (*A12_FIXED, *a13_rows("orin")),
    "xavier": a13_rows("xavier"),
    "nano": a13_rows("nano"),
    "host": (DEFAULT_PRESET_BY_DEVICE["host"],),
}
"""The default state grid: Orin at A.12's fixed constraints and A.13's rows, Xavier's and Nano's rows, host."""

PIXEL_GRID: Mapping[str, tuple[str, ...]] = {"orin": ("fixed:10", "fixed:16", "orin-12-2"), "xavier": ("xavier-18-4",)}
"""A small grid for pixel runs (each pixel step costs far more here)."""


@dataclass(frozen=True)
class Cell:
    device: str
    constraint: str
    seed: int

    def actor_id(self, index: int) -> str:
        """The budget stream's id of this cell (a Zenoh key chunk)."""
        return f"{self.device}-c{index}-s{self.seed}"


def split_constraint(entry: str) -> tuple[str | None, str]:
    """A ``--constraints`` entry: ``SPEC`` for every device, or ``DEVICE@SPEC`` for that device only."""
    device, at, spec = entry.partition("@")
    return (device, spec) if at else (None, entry)


def grid(
    devices: Sequence[str] | None, constraints: Sequence[str] | None, seeds: int, pixels: bool = False
) -> list[Cell]:
    """Cells of every device x constraint x seed. ``constraints`` entries are a spec for every
    device or ``DEVICE@SPEC`` for one; a device with none of its own gets its row of the default
    grid. Without ``devices``, the devices named by ``DEVICE@SPEC`` entries, else the default grid's."""
    base = PIXEL_GRID if pixels else DEFAULT_GRID
    entries = [split_constraint(c) for c in constraints or ()]
    named = list(dict.fromkeys(d for d, _ in entries if d is not None))
    chosen = list(devices) if devices else (named or list(base))
    cells = []
    for device in chosen:
        specs = [spec for d, spec in entries if d in (None, device)]
        if not specs:
            specs = list(base.get(device, (DEFAULT_PRESET_BY_DEVICE[device],)))
        cells += [Cell(device, spec, seed) for spec in specs for seed in range(seeds)]
    return cells


def aggregate(run: str, policy: str, records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Rows of eval.json from one run's per-(cell, seed) records, grouped by (device, constraint)."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["device"], r["constraint"]), []).append(r)
    rows = []
    for (device, constraint), recs in groups.items():
        per_seed = [float(np.mean(r["successes"])) if r["successes"] else 0.0 for r in recs]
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
                "episodes": sum(len(r["successes"]) for r in recs),
                "success_mean": round(float(np.mean(per_seed)), 4),
                "success_std": round(float(np.std(per_seed)), 4),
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
                "success_by_task": _by_task(recs),
            }
        )
    return rows


def _by_task(records: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Success per task over the records' episodes (records written before tasks were kept: none)."""
    outcomes: dict[str, list[bool]] = {}
    for r in records:
        for task, success in zip(r.get("tasks", ()), r["successes"], strict=False):
            outcomes.setdefault(task, []).append(bool(success))
    return {task: round(float(np.mean(v)), 4) for task, v in outcomes.items()}


def _section(title: str, columns: Sequence[str]) -> list[str]:
    """A markdown section's heading and its table's header."""
    return ["", f"## {title}", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]


def _constraint_order(spec: str) -> tuple[int, float, str]:
    """Fixed constraints first, then the rest, each by its nominal value."""
    kind, _, rest = spec.partition(":")
    if kind == "fixed":
        return (0, float(rest.rstrip("x")), spec)
    numbers = [p for p in spec.replace(":", "-").split("-") if p.replace(".", "", 1).isdigit()]
    return (1, float(numbers[0]) if numbers else 0.0, spec)


def markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """Table A.13's shape (success mean +/- std, misses, latency per device and constraint) and
    Table A.12's (per-component ms and share of the total, per constraint, on Orin)."""
    policies = list(dict.fromkeys(f"{r['policy']} ({r['run']})" for r in rows))
    index = {(r["device"], r["constraint"], f"{r['policy']} ({r['run']})"): r for r in rows}
    cells = sorted({(r["device"], r["constraint"]) for r in rows}, key=lambda dc: (dc[0], _constraint_order(dc[1])))
    lines = [
        "# Evaluation",
        "",
        "Success is Meta-World's info['success'] at any step of an episode; +/- is the standard deviation over "
        "evaluation seeds. Misses: share of all steps; 'feasible' counts only steps whose constraint leaves room "
        "for the policy's smallest executable network (infeasible: share of steps that no network could meet).",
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
                f"{100 * r['success_mean']:.1f} +/- {100 * r['success_std']:.1f}% success; "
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
    tasks = list(dict.fromkeys(t for r in rows for t in r.get("success_by_task", {})))
    if tasks:
        lines += _section("Success per task, over every cell of the grid", ["task", *policies])
        for task in [*tasks, "mean"]:
            entries = []
            for p in policies:
                scores = [
                    r["success_by_task"][t]
                    for r in rows
                    if f"{r['policy']} ({r['run']})" == p
                    for t in (tasks if task == "mean" else [task])
                    if t in r.get("success_by_task", {})
                ]
                entries.append(f"{100 * float(np.mean(scores)):.1f}%" if scores else "")
            lines.append(f"| {task} | " + " | ".join(entries) + " |")
    return "\n".join(lines) + "\n"


def plots(rows: Sequence[Mapping[str, Any]], out: Path) -> list[Path]:
    """success_<device>.png, misses_<device>.png (against constraint, a line per policy) and
    latency_components.png (stacked per constraint, per policy, on the first device)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    policies = list(dict.fromkeys(f"{r['policy']} ({r['run']})" for r in rows))
    for device in sorted({r["device"] for r in rows}):
        specs = sorted({r["constraint"] for r in rows if r["device"] == device}, key=_constraint_order)
        for metric, label, name in (
            ("success_mean", "success rate", "success"),
            ("miss_rate", "deadline-miss rate (all steps)", "misses"),
        ):
            fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(specs) + 2), 4))
            for p in policies:
                by = {r["constraint"]: r for r in rows if r["device"] == device and f"{r['policy']} ({r['run']})" == p}
                xs = [i for i, s in enumerate(specs) if s in by]
                ys = [by[specs[i]][metric] for i in xs]
                err = [by[specs[i]]["success_std"] for i in xs] if metric == "success_mean" else None
                ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=p)
            ax.set_xticks(range(len(specs)), specs, rotation=30, ha="right")
            ax.set_ylim(-0.02, 1.02)
            ax.set_xlabel("constraint (budget spec)")
            ax.set_ylabel(label)
            ax.set_title(f"{device}: {label} against the constraint")
            ax.grid(alpha=0.3)
            ax.legend()
            fig.tight_layout()
            path = out / f"{name}_{device}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            written.append(path)
    device = "orin" if any(r["device"] == "orin" for r in rows) else rows[0]["device"]
    specs = sorted({r["constraint"] for r in rows if r["device"] == device}, key=_constraint_order)
    fig, axes = plt.subplots(1, len(policies), figsize=(max(6, 0.8 * len(specs) + 2) * len(policies), 4), squeeze=False)
    colors = {"encoder": "#9467bd", "selection": "#ff7f0e", "adapter": "#17becf", "base": "#1f77b4"}
    for ax, p in zip(axes[0], policies, strict=True):
        by = {r["constraint"]: r for r in rows if r["device"] == device and f"{r['policy']} ({r['run']})" == p}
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
    """eval.json, eval.md and the plots under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "eval.json", {**meta, "rows": list(rows)})
    (out / "eval.md").write_text(markdown(rows))
    return [out / "eval.json", out / "eval.md", *plots(rows, out)]


__all__ = ["A12_FIXED", "DEFAULT_GRID", "PIXEL_GRID", "Cell", "aggregate", "grid", "markdown", "plots", "write"]
