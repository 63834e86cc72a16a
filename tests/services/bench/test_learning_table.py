"""The learning side-by-side's table on known results: means over runs with intervals, and the
probability that each system's run beats one of the first (SB3's)."""

from __future__ import annotations

import pytest

from services.bench.learning import table

TASKS = ("reach-v3", "button-press-v3")


def _result(system: str, seed: int, reach: float, button: float) -> dict:
    return {
        "system": system,
        "seed": seed,
        "train_s": 10.0 + seed,
        "successes": {"reach-v3": [reach >= 0.5] * 10, "button-press-v3": [i < 10 * button for i in range(10)]},
    }


def test_the_table_gives_intervals_over_runs_and_the_odds_of_beating_sb3() -> None:
    results = [_result("sb3", s, 0.0, 0.1 * s) for s in range(3)]
    results += [_result("sac", s, 1.0, 0.5 + 0.1 * s) for s in range(3)]
    markdown, report = table(results, TASKS)
    assert report["sb3"]["mean"]["success"] == pytest.approx(0.05)
    assert report["sac"]["mean"]["success"] == pytest.approx(0.8)
    assert report["sac"]["beats_sb3"]["probability"] == 1.0 and "beats_sb3" not in report["sb3"]
    assert report["sac"]["by_task"]["reach-v3"]["success"] == 1.0 and report["sac"]["train_s"] == 11.0
    assert "| sac | 3 | 80.0% [" in markdown and "| 1.00 [1.00, 1.00] |" in markdown
