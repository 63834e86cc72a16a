"""``modec eval`` as a user runs it: a trained run's checkpoint on a tiny grid, actors over Zenoh."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from modec.errors import ConfigError
from services.actor.evaluate import visit_order
from services.eval import EvalSettings

MODEC = [sys.executable, "-m", "services.cli"]


def test_eval_runs_a_trained_checkpoint_on_a_tiny_grid(tmp_path: Path) -> None:
    run = tmp_path / "trained"
    trained = subprocess.run(
        [
            *MODEC,
            "up",
            "--steps",
            "120",
            "--devices",
            "orin",
            "--tasks",
            "reach-v3,button-press-v3",
            "--sac-preset",
            "tiny",
            "--out",
            str(run),
            "--no-rerun",
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert trained.returncode == 0, trained.stdout + trained.stderr
    out = tmp_path / "eval"
    result = subprocess.run(
        [
            *MODEC,
            "eval",
            str(run),
            "--devices",
            "orin,xavier",
            "--constraints",
            "fixed:8,fixed:30,xavier@fixed:20",
            "--seeds",
            "2",
            "--max-episode-steps",
            "40",
            "--out",
            str(out),
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    rows = json.loads((out / "eval.json").read_text())["rows"]
    assert {(r["device"], r["constraint"]) for r in rows} == {
        ("orin", "fixed:8"), ("orin", "fixed:30"), ("xavier", "fixed:8"), ("xavier", "fixed:30"),
        ("xavier", "fixed:20"),  # a DEVICE@SPEC entry: that device only
    }  # fmt: skip
    for r in rows:
        # no --episodes: each seed visits every task of the run once
        assert r["policy"] == "static" and r["run"] == "trained" and r["seeds"] == 2 and r["episodes"] == 4
        assert set(r["success_by_task"]) == {"reach-v3", "button-press-v3"}
        assert set(r["components_ms"]) == {"encoder", "selection", "adapter", "base"}
    by = {(r["device"], r["constraint"]): r for r in rows}
    # static's full network (~11.6 ms on Orin, ~17.5 on Xavier) misses every 8 ms step, meets 30 ms ones
    assert by[("orin", "fixed:8")]["miss_rate"] == 1.0 and by[("orin", "fixed:8")]["infeasible_share"] == 1.0
    assert by[("orin", "fixed:30")]["miss_rate"] < 0.05 and by[("xavier", "fixed:30")]["miss_rate"] < 0.05
    assert (
        (out / "eval.md").exists() and (out / "success_orin.png").exists() and (out / "latency_components.png").exists()
    )
    bad = subprocess.run([*MODEC, "eval", str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no settings" in bad.stderr


def test_device_at_spec_constraints_are_checked_at_the_start() -> None:
    settings = EvalSettings(runs=["run"], constraints=["orin@fixed:8", "xavier@xavier-15-4", "fixed:30"])
    assert settings.constraints == ["orin@fixed:8", "xavier@xavier-15-4", "fixed:30"]
    with pytest.raises(ConfigError, match=r"--constraints mars@fixed:8: unknown device 'mars'"):
        EvalSettings(runs=["run"], constraints=["mars@fixed:8"])
    with pytest.raises(ConfigError, match=r"--constraints orin@bogus: unknown budget spec 'bogus'"):
        EvalSettings(runs=["run"], constraints=["orin@bogus"])
    with pytest.raises(ConfigError, match=r"orin is not among --devices \['xavier'\]"):
        EvalSettings(runs=["run"], devices=["xavier"], constraints=["orin@fixed:8"])


def test_seeds_with_fewer_episodes_than_tasks_start_at_other_tasks() -> None:
    tasks = list(range(10))
    assert visit_order(tasks, 0, 3)[:3] == [0, 1, 2]
    assert visit_order(tasks, 1, 3)[:3] == [3, 4, 5] and visit_order(tasks, 2, 3)[:3] == [6, 7, 8]
    assert visit_order(tasks, 3, 3)[:3] == [9, 0, 1]
    assert visit_order(tasks, 5, 10) == tasks  # one episode per task: every seed sees them all
    assert sorted(visit_order(tasks, 4, 3)) == tasks


def test_a_run_is_read_with_its_own_policys_settings_only(tmp_path: Path) -> None:
    """Another policy's settings group, as a run recorded it, may hold fields that no longer exist."""
    from services.eval import learner_settings

    (tmp_path / "settings").mkdir()
    recorded = {"policy": "rlaa", "rlaa_preset": "small", "rlaa": {"high_ratio": 0.5}, "drnet": {"gate_init": 1.0}}
    (tmp_path / "settings" / "learner-main.json").write_text(json.dumps({"settings": recorded}))
    settings = learner_settings(tmp_path)
    assert settings.policy == "rlaa" and settings.rlaa.high_ratio == 0.5
