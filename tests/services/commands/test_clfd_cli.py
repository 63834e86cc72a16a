"""``modec clfd train | eval | sweep`` as a user runs them, at tiny sizes (seed 001)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from modec.clfd.sweep import (
    EXPERIMENTS,
    RunSpec,
    experiment_specs,
    gate,
    load_runs,
    table_rows,
    unique_specs,
)

MODEC = [sys.executable, "-m", "services.cli"]
TINY = ["--tasks", '["openbox","bottle2shelf"]', "--demos", "[0,1,2]", "--stride", "100", "--iterations", "4"]
PNG = b"\x89PNG\r\n\x1a\n"


def modec(*args: str, ok: bool = True) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([*MODEC, *args], capture_output=True, text=True, timeout=600, env=env)
    if ok:
        assert result.returncode == 0, result.stderr[-3000:]
    return result


def test_train_then_eval_regenerates_the_same_trajectories(tmp_path: Path) -> None:
    out = tmp_path / "run"
    trained = modec("clfd", "train", *TINY, "--hypernet", "hn", "--target", "snode", "--seeds", "2", "--out", str(out))
    assert "trained 2 tasks x 2 seeds" in trained.stdout
    record = json.loads((out / "run.json").read_text())
    assert record["checkpoints"] == ["seed0.safetensors", "seed1.safetensors"]
    assert [r["seed"] for r in record["results"]] == [0, 1]
    first = record["results"][0]
    assert first["task_names"] == ["openbox", "bottle2shelf"] and first["eval_points"] == 11
    assert first["config"]["target"]["kind"] == "snode" and first["config"]["train"]["iterations"] == 4
    assert set(record["mean_summary"]) == {"ACC", "REM", "MS", "TE", "FS", "SSS", "CL_sco", "CL_stab"}
    assert (out / "errors.png").read_bytes()[:8] == PNG
    evaluated = modec("clfd", "eval", "--run", str(out))
    assert "wrote" in evaluated.stdout
    report = json.loads((out / "eval.json").read_text())
    for seed, result in zip(("seed0", "seed1"), record["results"], strict=True):
        rows = report["seeds"][seed]
        assert [r["task"] for r in rows] == ["openbox", "bottle2shelf"]
        for j, row in enumerate(rows):  # the checkpoint regenerates what training evaluated after the last task
            np.testing.assert_allclose(row["dtw"], result["dtw_errors"][-1][j], rtol=1e-4)
            np.testing.assert_allclose(row["threshold"], result["threshold"][j], rtol=1e-12)
            assert row["quaternion"] is not None and len(row["quaternion"]) == 3
    assert (out / "trajectories.png").read_bytes()[:8] == PNG


def test_train_on_lasa_has_positions_only(tmp_path: Path) -> None:
    out = tmp_path / "lasa"
    modec("clfd", "train", "--dataset", "lasa", "--tasks", '["Angle","Sshape"]', "--demos", "[0,1]", "--stride",
          "100", "--iterations", "3", "--hypernet", "chn", "--target", "node", "--out", str(out))  # fmt: skip
    result = json.loads((out / "run.json").read_text())["results"][0]
    assert result["dataset"] == "lasa" and result["quaternion_errors"] is None
    assert result["config"]["target"]["state_dim"] == 2
    assert np.shape(result["dtw_errors"]) == (2, 2, 2)


def test_bad_settings_stop_the_start_naming_the_problem(tmp_path: Path) -> None:
    bad_task = modec("clfd", "train", "--tasks", '["openbox","nosuchtask"]', "--out", str(tmp_path / "x"), ok=False)
    assert bad_task.returncode == 2 and "nosuchtask" in bad_task.stderr and "openbox" in bad_task.stderr
    bad_demo = modec("clfd", "sweep", "--demos", "[0,42]", "--out", str(tmp_path / "y"), ok=False)
    assert bad_demo.returncode == 2 and "42" in bad_demo.stderr
    twice = modec("clfd", "sweep", "--experiments", '["optimiser","optimiser"]', "--out", str(tmp_path / "z"), ok=False)
    assert twice.returncode == 2 and "repeats" in twice.stderr
    missing = modec("clfd", "eval", "--run", str(tmp_path / "nothing"), ok=False)
    assert missing.returncode == 2 and "no checkpoint" in missing.stderr
    assert not (tmp_path / "x").exists()


def test_the_three_experiments_cover_the_seeds_configurations() -> None:
    assert [len(experiment_specs(e)) for e in EXPERIMENTS] == [12, 12, 64]
    assert len(unique_specs(EXPERIMENTS)) == 84  # experiment 2's Kaiming runs are experiment 1's Adam runs
    assert RunSpec("chn", "snode", hypernet_layers=2, target_layers=8).id == "chn-snode-adam-kaiming-h2-t8"
    with pytest.raises(ValueError, match="unknown experiment"):
        experiment_specs("optimizer")


def test_sweep_writes_appendix_b_tables_plots_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    args = ["clfd", "sweep", *TINY, "--experiments", '["optimiser"]', "--seeds", "2", "--jobs", "2", "--out", str(out)]
    first = modec(*args)
    runs = load_runs(out / "runs")
    assert sorted(runs) == sorted(s.id for s in experiment_specs("optimiser"))
    assert all(len(r.results) == 2 for r in runs.values())
    report = json.loads((out / "report.json").read_text())
    assert set(report["gate"]) == {"hn-node", "chn-node", "hn-snode", "chn-snode"}
    assert report["gate"] == json.loads(json.dumps(gate(runs)))
    for system, g in report["gate"].items():
        assert g["counts"] == (g["first_task_dtw"] <= g["threshold"]), system
    assert set(report["experiments"]["optimiser"]) == {
        f"{t}-{o}" for t in ("node", "snode") for o in ("adam", "rmsprop", "sgd")
    }
    rows = table_rows({"hn": runs["hn-node-sgd-kaiming"], "chn": runs["chn-node-sgd-kaiming"]})
    assert set(rows) == {"HN", "CHN"}
    assert min(rows["HN"]["FS"], rows["CHN"]["FS"]) == 0.0 < max(rows["HN"]["FS"], rows["CHN"]["FS"])  # the larger
    for row in rows.values():
        assert all(0.0 <= row[c] <= 1.0 for c in ("ACC", "REM", "MS", "TE", "SSS")) and row["SSS"] == 1.0
    for entry in report["experiments"]["optimiser"].values():  # the criteria's intervals over the 2 seeds
        for system, intervals in entry["criteria_ci"].items():
            mean = entry["criteria"][system]
            assert all(intervals[c][0] <= mean[c] + 1e-6 and mean[c] - 1e-6 <= intervals[c][1] for c in intervals)
    text = (out / "report.md").read_text()
    assert "| MET | ACC | REM | MS | TE | FS | SSS | CL_sco | CL_stab |" in text
    assert "95% intervals over the 2 seeds (bootstrap, as `modec study`): HN ACC [" in text
    assert "### Optimiser: sNODE SGD" in text and "### Optimiser: sNODE SGD" in first.stdout
    for name in ("optimiser_node.png", "optimiser_snode.png"):
        assert (out / name).read_bytes()[:8] == PNG
    before = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    again = modec(*args)
    assert "configurations x" not in again.stderr  # nothing left to train: every run is read back
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")} == before
