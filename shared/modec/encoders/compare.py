"""SAC on raw pixels against SAC on each encoder's latents: the seed's Figure 17, on our tasks.

Every configuration (``raw``: the pixel network and its conv critic learned end to end; or one
encoder checkpoint, frozen on the actor) is trained by ``modec up`` for the same env steps on
each seed; the learning curve is the run's evaluation during training (deterministic episodes on
held-out goals, every ``eval_every`` env steps), so return and success are read at the same env
steps for every configuration. This module turns the runs' ``summary.json`` into the table
(final and mean-over-the-curve return, success, wall time, mean ± std over seeds) and the plot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modec.files import read_json

RAW = "raw"


def curve_of(summary: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The evaluation points of a finished run, by env steps."""
    return sorted(summary["learner"]["eval"]["curve"], key=lambda p: p["env_steps"])


def aggregate(runs: Mapping[str, Sequence[Path]]) -> dict[str, Any]:
    """Per configuration: the seeds' curves on common env steps, and their summary figures."""
    table: dict[str, Any] = {}
    for config, folders in runs.items():
        summaries = [read_json(Path(f) / "summary.json") for f in folders]
        curves = [curve_of(s) for s in summaries]
        common = sorted(set.intersection(*(set(p["env_steps"] for p in c) for c in curves))) if curves else []
        returns = np.array([[p["mean_return"] for p in c if p["env_steps"] in common] for c in curves])
        success = np.array([[p["success_rate"] for p in c if p["env_steps"] in common] for c in curves])
        if not common:
            table[config] = {"seeds": len(curves), "env_steps": [], "error": "no evaluation point common to the seeds"}
            continue
        table[config] = {
            "seeds": len(curves),
            "env_steps": common,
            "return_mean": returns.mean(0).tolist(),
            "return_std": returns.std(0).tolist(),
            "success_mean": success.mean(0).tolist(),
            "success_std": success.std(0).tolist(),
            "final_return": (float(returns[:, -1].mean()), float(returns[:, -1].std())),
            "curve_return": (float(returns.mean(1).mean()), float(returns.mean(1).std())),
            "final_success": (float(success[:, -1].mean()), float(success[:, -1].std())),
            "wall_s": float(np.mean([s.get("wall_s", float("nan")) for s in summaries])),
            "bytes_per_transition": float(np.mean([s["actors"][0].get("bytes_per_transition", 0) for s in summaries])),
            "encoder_ms": float(
                np.mean([s["actors"][0].get("latency_mean_ms", {}).get("encoder", 0.0) for s in summaries])
            ),
        }
    return table


def markdown(table: Mapping[str, Any], steps: int, tasks: str) -> str:
    lines = [
        f"# SAC on raw pixels against SAC on encoder latents ({tasks}, {steps} env steps per run)",
        "",
        "Mean ± std over seeds of the evaluation during training (deterministic, held-out goals).",
        "",
        "| configuration | seeds | final return | return over the curve | final success | "
        "bytes / transition | encoder ms (charged) | wall s / run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    ranked = sorted(table.items(), key=lambda kv: -kv[1].get("curve_return", (-np.inf,))[0])
    for config, row in ranked:
        if "error" in row:
            lines.append(f"| {config} | {row['seeds']} | {row['error']} | | | | | |")
            continue
        lines.append(
            f"| {config} | {row['seeds']} | {row['final_return'][0]:.1f} ± {row['final_return'][1]:.1f} | "
            f"{row['curve_return'][0]:.1f} ± {row['curve_return'][1]:.1f} | "
            f"{row['final_success'][0]:.2f} ± {row['final_success'][1]:.2f} | {row['bytes_per_transition']:.0f} | "
            f"{row['encoder_ms']:.2f} | {row['wall_s']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def plot(table: Mapping[str, Any], path: Path, title: str) -> None:
    """Return (top) and success (bottom) against env steps, mean and a band of one std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True)
    for config, row in table.items():
        if "error" in row:
            continue
        steps = np.asarray(row["env_steps"])
        for ax, key in ((top, "return"), (bottom, "success")):
            mean, std = np.asarray(row[f"{key}_mean"]), np.asarray(row[f"{key}_std"])
            style = {"color": "black", "linewidth": 2.5} if config == RAW else {}
            (line,) = ax.plot(steps, mean, label=config, **style)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    top.set_ylabel("evaluation return")
    bottom.set_ylabel("evaluation success")
    bottom.set_xlabel("env steps")
    top.set_title(title)
    top.legend(fontsize=8, ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
