"""``modec up --chaos``: real processes killed with SIGKILL mid-run, restarted, nothing lost.

Each test is a whole run on loopback Zenoh: the summary says what was killed, when each process
served again, and (from the learner's sequence numbers and its replay log read back) that no
acknowledged transition was lost or stored twice.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

MODEC = [sys.executable, "-m", "services.cli"]
TINY = [
    "--tasks",
    "reach-v3,button-press-v3",
    "--sac-preset",
    "tiny",
    "--actor.max-episode-steps",
    "50",
    "--actor.learner-timeout-s",
    "2",  # actors notice a dead learner fast (it speaks every second), and go on into their offline buffer
    "--eval.every",
    "0",
    "--no-rerun",
]


def up(tmp_path: Path, *args: str, timeout: float = 240) -> tuple[dict, subprocess.CompletedProcess]:
    out = tmp_path / "run"
    done = subprocess.run(
        [*MODEC, "up", "--out", str(out), *TINY, *args], capture_output=True, text=True, timeout=timeout
    )
    summary = json.loads((out / "summary.json").read_text())
    return summary, done


def check_nothing_lost(summary: dict) -> None:
    learner = summary["learner"]
    assert summary["transitions_lost"] == 0
    assert summary["duplicates"] == 0 and learner["replay_log"]["duplicate_batches_stored"] == 0
    assert summary["transitions_unacked"] == 0 and summary["offline_dropped"] == 0
    # every incarnation's stream is in the learner whole: what each process acknowledged is there
    by_stream = learner["transitions_received_by_stream"]
    for actor in summary["actors"]:
        assert by_stream[f"{actor['actor_id']}/{actor['incarnation']}"] >= actor["transitions_acked"]
    assert learner["replay_log"]["audited_rows"] == learner["transitions_received"]


def test_killed_actor_learner_and_budget_are_restarted_and_nothing_is_lost(tmp_path: Path) -> None:
    # long enough that the run outlasts the last kill (22 s) and its restart at this fleet's speed
    steps = 3000
    summary, done = up(
        tmp_path,
        "--devices",
        "orin,xavier",
        "--steps",
        str(steps),
        "--chaos",
        "kill:xavier-0@10,kill:learner@16,kill:budget@22",
        "--sac.buffer-size",
        "10000",  # every transition stays in the replay (tiny's 5000 would overwrite some)
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert summary["status"] == "finished"
    assert summary["restarts"] == {"budget": 1, "learner": 1, "orin-0": 0, "xavier-0": 1}
    assert [e["event"] for e in summary["chaos"]] == ["kill:xavier-0@10", "kill:learner@16", "kill:budget@22"]
    assert all(e["killed"] and e["recovered_after_s"] < 30 for e in summary["chaos"]), summary["chaos"]
    check_nothing_lost(summary)
    # the killed actor's first process (stepping by then: its part is written from its first step
    # on, every 2 s) stays in the summary beside its second
    xavier = [a for a in summary["actors"] if a["actor_id"] == "xavier-0"]
    assert [a["restart"] for a in xavier] == [0, 1] and xavier[0]["running"]  # its last part, written while running
    assert len({a["incarnation"] for a in xavier}) == 2
    assert sum(a["env_steps"] for a in xavier) >= steps  # the second went on for the steps left
    # the learner came back from its replay log (no checkpoint 16 s in): the replay was not lost
    learner = summary["learner"]
    assert learner["replay_log"]["recovered_batches"] > 0
    assert learner["transitions_received"] >= 2 * steps and learner["replay_size"] == learner["transitions_received"]
    # actors kept acting while the learner was down, and resent what it had not acknowledged
    assert sum(a["offline_steps_taken"] for a in summary["actors"]) > 0
    orin = next(a for a in summary["actors"] if a["actor_id"] == "orin-0")
    assert orin["learner_restarts_seen"] == 1 and orin["batches_resent"] > 0
    # weight versions kept increasing across the learner's restart, as every actor applied them
    for actor in summary["actors"]:
        versions = [int(v) for v in actor["weight_applied_at_by_version"]]
        assert versions == sorted(versions)
    killed_applied = [int(v) for v in xavier[0]["weight_applied_at_by_version"]]  # none if killed early
    assert learner["final_policy_version"] > max(killed_applied, default=xavier[0]["final_policy_version"])
    text = (tmp_path / "run" / "summary.md").read_text()
    assert "## Faults" in text and "xavier-0 (killed)" in text and "xavier-0 (restart 1)" in text


def test_a_process_failing_past_max_restarts_stops_the_run_with_its_name(tmp_path: Path) -> None:
    summary, done = up(
        tmp_path, "--devices", "orin", "--steps", "100000", "--chaos", "kill:orin-0@6", "--max-restarts", "0"
    )
    assert done.returncode == 1
    assert "orin-0 exited with code -9 after 0 restarts (--max-restarts 0)" in summary["status"]
    assert "orin-0 exited with code -9" in done.stderr


@pytest.mark.parametrize("policy", ["modec"])
def test_the_learner_of_another_policy_resumes_from_its_log_too(tmp_path: Path, policy: str) -> None:
    summary, done = up(
        tmp_path, "--policy", policy, "--devices", "orin", "--steps", "1500", "--chaos", "kill:learner@10"
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert summary["restarts"]["learner"] == 1 and summary["chaos"][0]["recovered_after_s"] < 30
    check_nothing_lost(summary)
    assert summary["learner"]["policy"] == policy and summary["learner"]["replay_log"]["recovered_batches"] > 0
