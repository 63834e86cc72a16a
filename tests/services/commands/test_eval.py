"""``modec eval`` as a user runs it: a trained run's checkpoint on a tiny grid, actors over Zenoh."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from modec.envs import sample_goals
from modec.errors import ConfigError
from services.commands.eval import EvalSettings, episode_steps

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
            "--actor.max-episode-steps",
            "40",
            "--sac-preset",
            "tiny",
            "--learning",
            "sac",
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
            "--goals",
            "3",
            "--out",
            str(out),
        ],  # fmt: skip
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    saved = json.loads((out / "eval.json").read_text())
    rows = saved["rows"]
    assert saved["max_episode_steps"] == {"trained": 40}  # the run's own episode length, read from its actors
    assert saved["goals"] == 3 and saved["seeds"] == 2 and saved["run_seeds"] == {"trained": 0}
    assert {(r["device"], r["constraint"]) for r in rows} == {
        ("orin", "fixed:8"), ("orin", "fixed:30"), ("xavier", "fixed:8"), ("xavier", "fixed:30"),
        ("xavier", "fixed:20"),  # a DEVICE@SPEC entry: that device only
    }  # fmt: skip
    # the goals of each evaluation seed: the sampler's for the run's seed, the same in every cell
    expected = {seed: sample_goals(0, seed, [0, 1], 3) for seed in (0, 1)}
    names = {"reach-v3": 0, "button-press-v3": 1}
    for r in rows:
        # 3 goals x 2 tasks x 2 seeds
        assert r["policy"] == "static" and r["run"] == "trained" and r["seeds"] == 2 and r["episodes"] == 12
        assert r["success_lo"] <= r["success_mean"] <= r["success_hi"]
        assert set(r["success_by_task"]) == {"reach-v3", "button-press-v3"}
        for figure in r["success_by_task"].values():
            assert figure["episodes"] == 6 and figure["success_lo"] <= figure["success"] <= figure["success_hi"]
        assert set(r["components_ms"]) == {"encoder", "selection", "adapter", "base"}
        for seed in (0, 1):
            for task, task_id in names.items():
                used = [g["variation"] for g in r["goals"] if g["seed"] == seed and g["task"] == task]
                assert used == list(expected[seed][task_id])
        assert all(len(g["goal"]) == 3 and 1 <= g["steps"] <= 40 for g in r["goals"])
        assert [g["goal"] for g in r["goals"]] == [g["goal"] for g in rows[0]["goals"]]
    text = (out / "eval.md").read_text()
    assert "| orin | fixed:8 | " in text and "] (12) success" in text and "## Goals" in text
    by = {(r["device"], r["constraint"]): r for r in rows}
    # static's full network (~11.6 ms on Orin, ~17.5 on Xavier) misses every 8 ms step, meets 30 ms ones
    assert by[("orin", "fixed:8")]["miss_rate"] == 1.0 and by[("orin", "fixed:8")]["infeasible_share"] == 1.0
    assert by[("orin", "fixed:30")]["miss_rate"] < 0.05 and by[("xavier", "fixed:30")]["miss_rate"] < 0.05
    assert (
        (out / "eval.md").exists() and (out / "success_orin.png").exists() and (out / "latency_components.png").exists()
    )
    bad = subprocess.run([*MODEC, "eval", str(tmp_path / "nothing")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no settings" in bad.stderr
    gone = subprocess.run([*MODEC, "eval", str(run), "--episodes", "4"], capture_output=True, text=True, timeout=120)
    assert gone.returncode == 2 and "--episodes is gone" in gone.stderr and "--goals" in gone.stderr


def test_device_at_spec_constraints_are_checked_at_the_start() -> None:
    settings = EvalSettings(runs=["run"], constraints=["orin@fixed:8", "xavier@xavier-15-4", "fixed:30"])
    assert settings.constraints == ["orin@fixed:8", "xavier@xavier-15-4", "fixed:30"]
    with pytest.raises(ConfigError, match=r"--constraints mars@fixed:8: unknown device 'mars'"):
        EvalSettings(runs=["run"], constraints=["mars@fixed:8"])
    with pytest.raises(ConfigError, match=r"--constraints orin@bogus: unknown budget spec 'bogus'"):
        EvalSettings(runs=["run"], constraints=["orin@bogus"])
    with pytest.raises(ConfigError, match=r"orin is not among --devices \['xavier'\]"):
        EvalSettings(runs=["run"], devices=["xavier"], constraints=["orin@fixed:8"])


def test_the_episode_length_is_the_runs_own(tmp_path: Path) -> None:
    (tmp_path / "settings").mkdir()
    with pytest.raises(ConfigError, match="give --max-episode-steps"):
        episode_steps(tmp_path)  # nothing recorded
    for actor in ("orin-0", "xavier-0"):
        (tmp_path / "settings" / f"actor-{actor}.json").write_text(json.dumps({"settings": {"max_episode_steps": 150}}))
    assert episode_steps(tmp_path) == 150
    (tmp_path / "settings" / "actor-nano-0.json").write_text(json.dumps({"settings": {"max_episode_steps": 90}}))
    with pytest.raises(ConfigError, match="different episode lengths"):
        episode_steps(tmp_path)
    defaults = EvalSettings(runs=["run"])
    assert defaults.goals == 10 and defaults.seeds == 1 and defaults.max_episode_steps is None
    with pytest.raises(ConfigError, match="--episodes is gone.*--goals"):
        EvalSettings(runs=["run"], episodes=3)


def test_a_run_is_read_with_its_own_policys_settings_only(tmp_path: Path) -> None:
    """Another policy's settings group, as a run recorded it, may hold fields that no longer exist."""
    from services.commands.eval import learner_settings

    (tmp_path / "settings").mkdir()
    recorded = {"policy": "rlaa", "rlaa_preset": "small", "rlaa": {"high_ratio": 0.5}, "drnet": {"gate_init": 1.0}}
    (tmp_path / "settings" / "learner-main.json").write_text(json.dumps({"settings": recorded}))
    settings = learner_settings(tmp_path)
    assert settings.policy == "rlaa" and settings.rlaa.high_ratio == 0.5
