"""A policy from the test tree (``example_policy.py``) is one module plus one name in
``MODEC_POLICY_MODULES``: ``modec up`` then takes ``--policy example``, ``--example.*`` and
``--example-preset`` like a built-in policy's, and its actor and learner processes run it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from modec.learning.replay_log import ReplayLog
from modec.policies.registry import POLICY_MODULES_ENV
from modec.wire.codec import decode
from modec.wire.models import TransitionBatch

HERE = Path(__file__).resolve().parent
MODEC = [sys.executable, "-m", "services.cli"]


def environment() -> dict[str, str]:
    path = os.pathsep.join([str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])
    return {**os.environ, POLICY_MODULES_ENV: "example_policy", "PYTHONPATH": path}


def modec(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([*MODEC, *args], env=environment(), capture_output=True, text=True, timeout=timeout)


def test_the_registered_policy_gets_its_settings_from_the_registry() -> None:
    shown = modec("up", "--help")
    assert shown.returncode == 0, shown.stderr
    assert "--example.hidden" in shown.stdout and "--example-preset" in shown.stdout
    choices = " ".join(shown.stdout.split("policy the run trains:", 1)[1].split("(default", 1)[0].split())
    assert choices == "static, modec, dsnet, d2nn, drnet, rlaa, example"
    # without the module the policy does not exist, and the start says so
    bare = subprocess.run(
        [*MODEC, "up", "--policy", "example"], capture_output=True, text=True, timeout=120, env=dict(os.environ)
    )
    assert bare.returncode != 0 and "policy 'example' is unknown" in bare.stderr
    bad = modec("up", "--policy", "example", "--example-preset", "huge")
    assert bad.returncode != 0 and "unknown example preset 'huge'" in bad.stderr, bad.stderr[-2000:]


def test_modec_up_runs_the_registered_policy_in_its_actor_and_learner(tmp_path: Path) -> None:
    out = tmp_path / "run"
    steps = 400
    done = modec(
        "up",
        "--policy",
        "example",
        "--example-preset",
        "wide",
        "--example.hidden",
        "48",
        "--devices",
        "orin,xavier",
        "--tasks",
        "reach-v3,button-press-v3",
        "--steps",
        str(steps),
        "--sac-preset",
        "tiny",
        "--learning",
        "sac",
        "--actor.max-episode-steps",
        "50",
        "--eval.every",
        "0",
        "--no-rerun",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    learner = summary["learner"]
    assert learner["policy"] == "example" and learner["transitions_received"] == 2 * steps
    assert learner["updates_by_schedule"]["sac"] > 0 and summary["transitions_lost"] == 0
    recorded = json.loads((out / "settings.json").read_text())
    assert recorded["settings"]["example"]["hidden"] == 48 and recorded["sources"]["example.hidden"] == "cli"
    assert recorded["processes"]["learner"]["example_preset"] == "wide"
    # every transition carries the policy's own column, with the width the actors ran
    replay_log = ReplayLog(out / "learner" / "replay-log")
    batches = [decode(payload, TransitionBatch) for _, payload in replay_log.read(replay_log.first_record)]
    replay_log.close()
    assert {b.policy for b in batches} == {"example"} and {b.device for b in batches} == {"orin", "xavier"}
    widths = np.concatenate([b["hidden_used"] for b in batches])
    assert len(widths) == 2 * steps and set(widths.tolist()) == {48}
