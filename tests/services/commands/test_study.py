"""``modec study`` as a user runs it: two policies x two seeds at the tiny preset, stopped half way
and started again, then the report; its command line checked before anything starts."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import wait_until

from modec.errors import ConfigError
from services.commands.study import StudySettings, check_up_arguments, forward_up_arguments, split_arguments

MODEC = [sys.executable, "-m", "services.cli"]
TINY_UP = [
    "--learning", "sac", "--steps", "60", "--devices", "orin", "--tasks", "reach-v3,button-press-v3",
    "--actor.max-episode-steps", "30", "--sac-preset", "tiny", "--eval.every", "0",
]  # fmt: skip


def study(out: Path) -> list[str]:
    return [
        *MODEC, "study", "--policies", "static,modec", "--seeds", "2", "--out", str(out),
        "--constraints", "orin@fixed:8,orin@fixed:1000", "--goals", "2", "--eval-parallel", "1", *TINY_UP,
    ]  # fmt: skip


def test_a_study_stopped_half_way_goes_on_where_it_stopped(tmp_path: Path) -> None:
    out = tmp_path / "study"
    first = subprocess.Popen(study(out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:  # stop it once its first run is evaluated: the second one is training or being evaluated
        wait_until(lambda: len(list(out.glob("evals/*/eval.json"))) >= 1 or first.poll() is not None, 900, 0.5)
    finally:
        os.killpg(first.pid, signal.SIGTERM)
        first.wait(timeout=120)
    done_before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("evals/*/eval.json")}
    assert done_before, first.stdout.read().decode()[-3000:] if first.stdout else ""
    assert len(done_before) < 4, "the study finished before it could be stopped"

    again = subprocess.run(study(out), capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert f"{len(done_before)} of 4 runs trained and evaluated before: kept" in again.stderr
    for name, mtime in done_before.items():  # kept, not evaluated again
        assert (out / "evals" / name / "eval.json").stat().st_mtime_ns == mtime
    assert "about" in again.stdout and "min left" in again.stdout  # the progress line

    report = json.loads((out / "study.json").read_text())
    assert report["cells"] == ["orin@fixed:8", "orin@fixed:1000"]
    assert set(report["policies"]) == {"static", "modec"}
    for policy in ("static", "modec"):
        entry = report["policies"][policy]
        assert entry["seeds"] == [0, 1]
        cell = entry["cells"]["orin@fixed:8"]
        assert cell["mean"]["runs"] == 2 and 0 <= cell["mean"]["lo"] <= cell["mean"]["value"] <= cell["mean"]["hi"] <= 1
        assert {"iqm", "miss_rate", "miss_rate_feasible", "latency_p95_ms", "component_share"} <= set(cell)
        free = entry["cells"]["orin@fixed:1000"]["mean"]["value"]  # nothing to retain of no success at all
        assert ("retained" in cell) == (free > 0)
    assert set(report["improvement"]) == {"static"}
    assert [c["key"] for c in report["claims"]] == [  # no DS-Net here
        "modec>static",
        "modec-misses<static",
        "a12-share@fixed:8",
    ]
    for seed in (0, 1):  # every run trained with the study's modec up options, its own policy and seed
        settings = json.loads((out / "runs" / f"modec-s{seed}" / "settings.json").read_text())["settings"]
        assert (settings["policy"], settings["seed"], settings["learning"], settings["steps"]) == (
            "modec",
            seed,
            "sac",
            60,
        )
    text = (out / "study.md").read_text()
    assert "## The seed's claims" in text and "| orin@fixed:8 |" in text
    retained = all("retained" in report["policies"][p]["cells"]["orin@fixed:8"] for p in ("static", "modec"))
    pngs = {"study_success_orin.png", "study_misses_orin.png", "study_tasks.png"}
    pngs |= {"study_retained_orin.png"} if retained else set()
    assert {p.name for p in out.glob("*.png")} == pngs


def test_the_study_splits_its_own_options_from_modec_ups() -> None:
    own, rest = split_arguments(
        ["--seeds", "2", "--learning", "sac", "--out=x", "--sac.batch-size", "16", "--jobs", "2"]
    )
    assert own == ["--seeds", "2", "--out=x", "--jobs", "2"]
    assert rest == ["--learning", "sac", "--sac.batch-size", "16"]
    assert forward_up_arguments(["--seeds", "1", "--steps", "5"]) == ["--seeds", "1", "--up-args", '["--steps", "5"]']
    with pytest.raises(ConfigError, match="not both"):
        forward_up_arguments(["--up-args", "[]", "--steps", "5"])


def test_a_bad_modec_up_option_stops_the_study_before_it_starts(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="--policies"):
        check_up_arguments(StudySettings(out=tmp_path, up_args=["--policy", "modec"]))
    result = subprocess.run([*study(tmp_path / "s"), "--steps", "0"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "steps" in result.stderr, result.stderr
    assert not (tmp_path / "s" / "runs").exists()
    result = subprocess.run(
        [*MODEC, "study", "--out", str(tmp_path / "t"), "--constraints", "fixed:8"], capture_output=True, text=True
    )
    assert result.returncode == 2 and "name the device, DEVICE@SPEC" in result.stderr, result.stderr
