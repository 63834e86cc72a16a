"""modec.evaluation.grid: the grid, the aggregation over seeds, the tables and the plots, on known inputs."""

from __future__ import annotations

from pathlib import Path

import pytest

from modec.evaluation.grid import DEFAULT_GRID, aggregate, grid, markdown, write


def record(device: str, constraint: str, seed: int, successes: list[bool], misses: int, steps: int = 100) -> dict:
    return {
        "device": device,
        "constraint": constraint,
        "seed": seed,
        "successes": successes,
        "steps": steps,
        "misses": misses,
        "feasible_steps": steps - 10,
        "feasible_misses": max(0, misses - 10),
        "executed_fraction_sum": 0.5 * steps,
        "components_ms_sum": {"encoder": 0.0, "selection": 0.5 * steps, "adapter": 0.5 * steps, "base": 6.0 * steps},
        "latency_ms": [7.0] * (steps // 2) + [8.0] * (steps - steps // 2),
        "smallest_network_ms": 4.7,
    }


def test_the_default_grid_is_the_seeds_tables() -> None:
    assert DEFAULT_GRID["orin"][:5] == ("fixed:8", "fixed:10", "fixed:12", "fixed:14", "fixed:16")
    assert DEFAULT_GRID["orin"][5:] == ("orin-10-2", "orin-12-1", "orin-12-2", "orin-12-4", "orin-14-2")
    assert DEFAULT_GRID["xavier"] == ("xavier-15-4", "xavier-18-1.5", "xavier-18-4", "xavier-18-6", "xavier-21-4")
    assert len(DEFAULT_GRID["nano"]) == 5 and DEFAULT_GRID["host"] == ("host-1-0.1",)
    cells = grid(None, None, seeds=3)
    assert len(cells) == 3 * (10 + 5 + 5 + 1)
    custom = grid(["orin", "nano"], ["fixed:9", "normal:9:3"], seeds=2)
    assert [(c.device, c.constraint, c.seed) for c in custom][:3] == [
        ("orin", "fixed:9", 0),
        ("orin", "fixed:9", 1),
        ("orin", "normal:9:3", 0),
    ]
    assert len({c.actor_id(i) for i, c in enumerate(custom)}) == len(custom)


def test_success_is_averaged_per_seed_and_its_std_is_over_seeds() -> None:
    records = [
        record("orin", "fixed:8", 0, [True, False], misses=20),
        record("orin", "fixed:8", 1, [True, True], misses=10),
        record("orin", "fixed:8", 2, [False, False], misses=0),
    ]
    (row,) = aggregate("run-a", "modec", records)
    assert (row["policy"], row["run"], row["device"], row["constraint"]) == ("modec", "run-a", "orin", "fixed:8")
    assert row["seeds"] == 3 and row["episodes"] == 6
    assert row["success_mean"] == pytest.approx(0.5)  # seeds at 0.5, 1.0, 0.0
    assert row["success_std"] == pytest.approx(0.4082, abs=1e-4)
    assert row["miss_rate"] == pytest.approx(30 / 300)
    assert row["miss_rate_feasible"] == pytest.approx(10 / 270, abs=1e-4) and row["infeasible_share"] == pytest.approx(
        0.1
    )
    assert row["latency_ms"] == {"p50": 7.5, "p95": 8.0}
    assert row["components_ms"] == {"encoder": 0.0, "selection": 0.5, "adapter": 0.5, "base": 6.0}
    assert row["executed_fraction"] == 0.5


def test_the_files_hold_both_tables_and_every_plot(tmp_path: Path) -> None:
    rows = aggregate("a", "modec", [record("orin", c, 0, [True], 5) for c in ("fixed:8", "fixed:16", "orin-12-2")])
    rows += aggregate("b", "static", [record("orin", c, 0, [False], 50) for c in ("fixed:8", "fixed:16", "orin-12-2")])
    written = write(tmp_path, rows, {"runs": ["a", "b"]})
    assert {p.name for p in written} == {
        "eval.json",
        "eval.md",
        "success_orin.png",
        "misses_orin.png",
        "latency_components.png",
    }
    assert all(p.stat().st_size > 1000 for p in written if p.suffix == ".png")
    text = markdown(rows)
    assert "Table A.13's shape" in text and "Table A.12's shape" in text
    assert "| orin | fixed:8 | 100.0 +/- 0.0% success" in text
    assert text.index("fixed:8") < text.index("fixed:16") < text.index("orin-12-2")  # fixed first, in order
    assert "| static (b) | fixed:16 | 0.00 ms (0.0%) | 0.50 ms (7.1%)" in text


def test_success_by_task_is_over_every_episode_of_the_task_and_tabled() -> None:
    a = record("orin", "fixed:8", 0, [True, False, True], misses=0)
    b = record("orin", "fixed:8", 1, [False, False, True], misses=0)
    a["tasks"], b["tasks"] = ["reach-v3", "push-v3", "door-open-v3"], ["push-v3", "door-open-v3", "reach-v3"]
    (row,) = aggregate("run-a", "modec", [a, b])
    assert row["success_by_task"] == {"reach-v3": 1.0, "push-v3": 0.0, "door-open-v3": 0.5}
    text = markdown([row])
    assert "## Success per task" in text
    assert "| door-open-v3 | 50.0% |" in text and "| mean | 50.0% |" in text


def test_device_at_spec_entries_give_each_device_its_own_constraints() -> None:
    cells = grid(None, ["orin@fixed:8", "orin@orin-12-2", "xavier@xavier-15-4"], seeds=1)
    assert [(c.device, c.constraint) for c in cells] == [
        ("orin", "fixed:8"),
        ("orin", "orin-12-2"),
        ("xavier", "xavier-15-4"),
    ]
    mixed = grid(["orin", "nano"], ["fixed:20", "orin@fixed:8"], seeds=1)
    assert [(c.device, c.constraint) for c in mixed] == [
        ("orin", "fixed:20"),
        ("orin", "fixed:8"),
        ("nano", "fixed:20"),
    ]
    own = grid(["orin", "nano"], ["orin@fixed:8"], seeds=1)  # nano has none of its own: its default row
    assert [c.constraint for c in own if c.device == "nano"] == list(DEFAULT_GRID["nano"])
