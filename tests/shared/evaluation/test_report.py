"""modec.evaluation.report: rows of eval.json, their intervals, the tables and the plots, on known inputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from modec.evaluation.report import aggregate, markdown, summarize, write

TASKS = ("reach-v3", "push-v3")


def record(device: str, constraint: str, seed: int, successes: list[bool], misses: int, steps: int = 100) -> dict:
    """One (cell, seed) as an evaluation actor writes it: episodes alternate over TASKS, goal i of each."""
    episodes = [
        {
            "task": TASKS[i % 2],
            "variation": 10 * seed + i // 2,
            "goal": [0.1, 0.8, 0.05 * i],
            "rand_vec": [0.0, 0.6, 0.02, 0.1, 0.8, 0.05 * i],
            "success": success,
            "steps": 40 if success else 500,
            "return": 1.0,
        }
        for i, success in enumerate(successes)
    ]
    return {
        "device": device,
        "constraint": constraint,
        "seed": seed,
        "episodes": episodes,
        "steps": steps,
        "misses": misses,
        "feasible_steps": steps - 10,
        "feasible_misses": max(0, misses - 10),
        "executed_fraction_sum": 0.5 * steps,
        "components_ms_sum": {"encoder": 0.0, "selection": 0.5 * steps, "adapter": 0.5 * steps, "base": 6.0 * steps},
        "latency_ms": [7.0] * (steps // 2) + [8.0] * (steps - steps // 2),
        "smallest_network_ms": 4.7,
    }


def test_a_cells_success_carries_its_episodes_and_wilson_interval() -> None:
    records = [
        record("orin", "fixed:8", 0, [True, False, True, True, False], misses=20),
        record("orin", "fixed:8", 1, [True, True, False, True, False], misses=10),
    ]
    (row,) = aggregate("run-a", "modec", records)
    assert (row["policy"], row["run"], row["device"], row["constraint"]) == ("modec", "run-a", "orin", "fixed:8")
    assert row["seeds"] == 2 and row["episodes"] == 10 and row["successes"] == 6
    assert row["success_mean"] == 0.6 and row["success_std"] == 0.0  # both seeds at 3/5
    assert (row["success_lo"], row["success_hi"]) == pytest.approx((0.3127, 0.8318), abs=1e-4)  # Wilson of 6/10
    assert row["steps_to_success_mean"] == 40.0
    assert row["miss_rate"] == pytest.approx(30 / 200)
    assert row["miss_rate_feasible"] == pytest.approx(10 / 180, abs=1e-4) and row["infeasible_share"] == 0.1
    assert row["latency_ms"] == {"p50": 7.5, "p95": 8.0}
    assert row["components_ms"] == {"encoder": 0.0, "selection": 0.5, "adapter": 0.5, "base": 6.0}
    assert row["executed_fraction"] == 0.5
    # per task, with n and interval: reach got episodes 0, 2, 4 of each seed
    assert row["success_by_task"]["reach-v3"] == {
        "success": 0.5,
        "success_lo": 0.1876,
        "success_hi": 0.8124,
        "episodes": 6,
    }
    assert row["success_by_task"]["push-v3"]["success"] == 0.75 and row["success_by_task"]["push-v3"]["episodes"] == 4
    # the goals used: seed, task, variation index, goal position, and how each went
    assert len(row["goals"]) == 10
    assert row["goals"][0] == {**records[0]["episodes"][0], "seed": 0}
    assert [g["variation"] for g in row["goals"] if g["task"] == "reach-v3"] == [0, 1, 2, 10, 11, 12]


def test_means_over_cells_and_over_runs_have_bootstrap_intervals() -> None:
    rows = []
    for run, shares in (("a", (4, 2)), ("b", (3, 1)), ("c", (5, 3))):
        for constraint, k in zip(("fixed:8", "fixed:16"), shares, strict=True):
            rows += aggregate(run, "modec", [record("orin", constraint, 0, [True] * k + [False] * (6 - k), 0)])
    rows += aggregate("d", "static", [record("orin", "fixed:8", 0, [False] * 6, 0)])
    summary = summarize(rows)
    by_run = {e["run"]: e for e in summary["runs"]}
    a = by_run["a"]
    assert a["cells"] == 2 and a["episodes"] == 12 and a["success"] == 0.5
    assert a["success_lo"] < 0.5 < a["success_hi"]
    assert set(a["success_by_task"]) == set(TASKS) and a["success_by_task"]["reach-v3"]["episodes"] == 6
    # a run of one cell: that cell's Wilson interval (0 of 6 is not "0% for sure")
    assert by_run["d"]["success"] == 0.0 and by_run["d"]["success_hi"] == pytest.approx(0.3903, abs=1e-4)
    (modec,) = summary["policies"]  # static has one run: no mean over runs
    assert modec["policy"] == "modec" and modec["runs"] == 3 and modec["cells"] == 2
    assert modec["success"] == pytest.approx((4 + 2 + 3 + 1 + 5 + 3) / 36, abs=1e-4)
    assert modec["success_lo"] <= modec["success"] <= modec["success_hi"]
    assert summarize(rows) == summary  # seeded: reproducible
    text = markdown(rows, summary)
    assert "## Mean over training runs" in text and "| modec | 2 | " in text


def test_the_files_hold_every_table_the_goals_and_every_plot(tmp_path: Path) -> None:
    specs = ("fixed:8", "fixed:16", "orin-12-2")
    rows = aggregate("a", "modec", [record("orin", c, 0, [True, True, False, True], 5) for c in specs])
    rows += aggregate("b", "static", [record("orin", c, 0, [False] * 4, 50) for c in specs])
    written = write(tmp_path, rows, {"runs": ["a", "b"]})
    assert {p.name for p in written} == {
        "eval.json",
        "eval.md",
        "success_orin.png",
        "misses_orin.png",
        "latency_components.png",
    }
    assert all(p.stat().st_size > 1000 for p in written if p.suffix == ".png")
    saved = json.loads((tmp_path / "eval.json").read_text())
    assert saved["runs"] == ["a", "b"] and saved["statistics"]["bootstrap_reps"] == 2000
    assert [e["run"] for e in saved["summary"]["runs"]] == ["a", "b"]
    assert saved["rows"][0]["goals"][0]["goal"] == [0.1, 0.8, 0.0]
    text = (tmp_path / "eval.md").read_text()
    assert "Table A.13's shape" in text and "Table A.12's shape" in text
    assert "| orin | fixed:8 | 75.0% [30.1, 95.4] (4) success" in text  # Wilson of 3/4
    assert text.index("fixed:8") < text.index("fixed:16") < text.index("orin-12-2")  # fixed first, in order
    assert "| static (b) | fixed:16 | 0.00 ms (0.0%) | 0.50 ms (7.1%)" in text
    assert "## Success per task, mean over every cell of the grid" in text
    assert "| reach-v3 | 50.0% [" in text and "(6) |" in text
    assert "| mean over cells | 75.0% [" in text
    assert "## Goals" in text and "| a | 0 | reach-v3 | 0, 1 |" in text
    assert "Mean over training runs" not in text  # one run per policy
