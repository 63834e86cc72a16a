"""SAC on raw pixels against SAC on each encoder's latents: the seed's Figure 17, on our tasks.

Every configuration (``raw``: the pixel network and its conv critic learned end to end; or one
encoder checkpoint, frozen on the actor) is trained by ``modec up`` for the same env steps on
each seed; the learning curve is the run's evaluation during training (deterministic episodes on
held-out goals, every ``eval_every`` env steps), read at the same nominal env steps for every
configuration. Every run keeps SAC's replay ratio exactly (``--offline-steps 0``: an actor never
steps past its credits), so a slow learner (raw pixels) gets as many updates per env step as a
fast one and only takes longer. This module turns the runs' ``summary.json`` into the table
(final and mean-over-the-curve return, success, wall time: the mean over seeds with its bootstrap
interval, as :mod:`modec.evaluation.study` reports; each encoder's probability of beating raw
pixels) and the plot (mean and one std).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from modec.files import read_json
from modec.stats import improvement_probability, mean_over_runs

RAW = "raw"


def curve_of(summary: Mapping[str, Any], every: int) -> dict[int, dict[str, Any]]:
    """A finished run's evaluation points by their nominal env steps (a multiple of ``every``):
    a request goes out at the first batch past each multiple, so the reported env steps run a
    batch over it; an evaluation the evaluator skipped (a newer request came while it was busy)
    is simply absent."""
    points: dict[int, dict[str, Any]] = {}
    for point in sorted(summary["learner"]["eval"]["curve"], key=lambda p: p["env_steps"]):
        points.setdefault(every * (point["env_steps"] // every), point)
    return points


def _mean_and_std(curves: list[dict[int, dict[str, Any]]], steps: list[int], key: str, name: str) -> dict:
    """``<name>_mean`` and ``<name>_std`` at each of ``steps``, over the curves that have it."""
    values = [[c[k][key] for c in curves if k in c] for k in steps]
    return {f"{name}_mean": [float(np.mean(v)) for v in values], f"{name}_std": [float(np.std(v)) for v in values]}


def aggregate(runs: Mapping[str, Sequence[Path]], every: int) -> dict[str, Any]:
    """Per configuration: the mean and std over seeds at each nominal env step (``n``: the seeds
    that have it), and the summary figures over the steps every seed has."""
    table: dict[str, Any] = {}
    for config, folders in runs.items():
        summaries = [read_json(Path(f) / "summary.json") for f in folders]
        curves = [curve_of(s, every) for s in summaries]
        steps = sorted(set().union(*curves)) if curves else []
        common = [k for k in steps if all(k in c for c in curves)]
        if not common:
            table[config] = {
                "seeds": len(curves),
                "env_steps": steps,
                "error": "no evaluation point common to the seeds",
            }
            continue

        returns = np.array([[c[k]["mean_return"] for k in common] for c in curves])
        success = np.array([[c[k]["success_rate"] for k in common] for c in curves])
        actors = [s["actors"][0] for s in summaries]
        table[config] = {
            "seeds": len(curves),
            "env_steps": steps,
            "n": [sum(k in c for c in curves) for k in steps],
            **_mean_and_std(curves, steps, "mean_return", "return"),
            **_mean_and_std(curves, steps, "success_rate", "success"),
            "final_env_steps": common[-1],
            "final_return": (float(returns[:, -1].mean()), float(returns[:, -1].std())),
            "curve_return": (float(returns.mean(1).mean()), float(returns.mean(1).std())),
            "final_success": (float(success[:, -1].mean()), float(success[:, -1].std())),
            # the study's statistics (modec.stats): 95% bootstrap intervals over the seeds
            "final_return_ci": _interval(returns[:, -1:]),
            "curve_return_ci": _interval(returns.mean(1, keepdims=True)),
            "final_success_ci": _interval(success[:, -1:]),
            "curve_returns": [float(v) for v in returns.mean(1)],
            "updates": float(np.mean([s["learner"]["updates"] for s in summaries])),
            "wall_s": float(np.mean([s.get("wall_s", float("nan")) for s in summaries])),
            "bytes_per_transition": float(np.mean([a.get("bytes_per_transition", 0) for a in actors])),
            "encoder_ms": float(np.mean([a.get("latency_mean_ms", {}).get("encoder", 0.0) for a in actors])),
        }
    raw = table.get(RAW, {}).get("curve_returns")
    for config, row in table.items():
        if config != RAW and raw and "curve_returns" in row:  # P(a run on these latents beats a raw-pixel run)
            e = improvement_probability(np.array(row["curve_returns"])[:, None], np.array(raw)[:, None])
            row["beats_raw"] = e.interval(count=None)
    return table


def _interval(scores: np.ndarray) -> tuple[float, float]:
    """The 95% interval over seeds of the mean of ``scores`` (seeds x 1), as every study reports it."""
    e = mean_over_runs(scores)
    return (round(e.lo, 4), round(e.hi, 4))


def markdown(table: Mapping[str, Any], steps: int, tasks: str) -> str:
    lines = [
        f"# SAC on raw pixels against SAC on encoder latents ({tasks}, {steps} env steps per run)",
        "",
        "Mean over seeds of the evaluation during training (deterministic, held-out goals) with its 95% "
        "stratified-bootstrap interval over the seeds (as `modec study`); final: the last evaluation every seed "
        "has, at the env steps given; over the curve: the mean of the evaluations every seed has. P(beats raw): "
        "the probability that a run on the latents has a higher return over the curve than a raw-pixel run "
        "(rliable's probability of improvement, with its interval).",
        "",
        "| configuration | seeds | final return (at env steps) | return over the curve | final success | "
        "P(beats raw) | updates | bytes / transition | encoder ms (charged) | wall s / run |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    ranked = sorted(table.items(), key=lambda kv: -kv[1].get("curve_return", (-np.inf,))[0])
    for config, row in ranked:
        if "error" in row:
            lines.append(f"| {config} | {row['seeds']} | {row['error']} | | | | | | | |")
            continue
        (r_lo, r_hi), (c_lo, c_hi), (s_lo, s_hi) = (
            row["final_return_ci"],
            row["curve_return_ci"],
            row["final_success_ci"],
        )
        beats = row.get("beats_raw")
        versus = f"{beats['value']:.2f} [{beats['lo']:.2f}, {beats['hi']:.2f}]" if beats else "-"
        lines.append(
            f"| {config} | {row['seeds']} | {row['final_return'][0]:.1f} [{r_lo:.1f}, {r_hi:.1f}] "
            f"({row['final_env_steps']}) | {row['curve_return'][0]:.1f} [{c_lo:.1f}, {c_hi:.1f}] | "
            f"{row['final_success'][0]:.2f} [{s_lo:.2f}, {s_hi:.2f}] | {versus} | {row['updates']:.0f} | "
            f"{row['bytes_per_transition']:.0f} | {row['encoder_ms']:.2f} | {row['wall_s']:.0f} |"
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
            (line,) = ax.plot(steps, mean, marker="o", markersize=4, label=config, **style)
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    top.set_ylabel("evaluation return")
    bottom.set_ylabel("evaluation success")
    bottom.set_xlabel("env steps")
    top.set_title(title)
    top.legend(fontsize=8, ncol=2)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
