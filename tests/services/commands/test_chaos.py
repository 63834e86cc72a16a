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
    "--learning",
    "sac",  # the fleet's mechanics under the seed's protocol (modec up's default is dagger)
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


def up(tmp_path: Path, *args: str, timeout: float = 600) -> tuple[dict, subprocess.CompletedProcess]:
    """``modec up`` to its end (``timeout``: only for a run that hangs, generous for a slow machine)."""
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
    # every incarnation's stream is in the learner whole: what each process acknowledged is there (a
    # process killed before its first batch has no stream there, and had nothing acknowledged)
    by_stream = learner["transitions_received_by_stream"]
    for actor in summary["actors"]:
        assert by_stream.get(f"{actor['actor_id']}/{actor['incarnation']}", 0) >= actor["transitions_acked"]
    assert [s["stream"] for s in summary["streams"]] == [
        f"{a['actor_id']}/{a['incarnation']}" for a in summary["actors"]
    ]
    assert all(s["held"] >= s["acked"] and s["lost"] == 0 for s in summary["streams"]), summary["streams"]
    assert learner["replay_log"]["audited_rows"] == learner["transitions_received"]


def check_served_again(summary: dict, backoff_s: float = 0.5) -> None:
    """Every process killed came back: a restart of it served (its liveliness token was seen),
    after the back-off of its first restart. How long that takes is the machine's speed; a process
    that never came back would leave the run unfinished."""
    for event in summary["chaos"]:
        assert event["killed"] and event.get("recovered_after_s", 0.0) >= backoff_s, summary["chaos"]


# points of the run, not seconds (on a slow machine the actors may not step 10 s in): xavier-0 600 of
# its steps in, the learner and the budget service at 1800 and 2400 of the fleet's 6000
KILLS = ["kill:xavier-0@600steps", "kill:learner@1800steps", "kill:budget@2400steps"]
# the learner stays down longer than the actors' --actor.learner-timeout-s 2: they notice, step on
# offline and hold what it did not acknowledge. With the default 0.5 s a forked learner can serve
# again before an actor that was waiting for credits noticed, with nothing of it unacknowledged:
# then it rightly resends nothing, and the resend would go untested.
BACKOFF_S = 3.0


def test_killed_actor_learner_and_budget_are_restarted_and_nothing_is_lost(tmp_path: Path) -> None:
    steps = 3000  # an actor's: the run outlasts the last kill and its restart by thousands of steps
    summary, done = up(
        tmp_path,
        "--devices",
        "orin,xavier",
        "--steps",
        str(steps),
        "--chaos",
        ",".join(KILLS),
        "--sac.buffer-size",
        "10000",  # every transition stays in the replay (tiny's 5000 would overwrite some)
        "--restart-backoff-s",
        str(BACKOFF_S),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert summary["status"] == "finished"
    assert summary["restarts"] == {"budget": 1, "learner": 1, "orin-0": 0, "xavier-0": 1}
    assert [e["event"] for e in summary["chaos"]] == KILLS
    # each when due: the fleet's steps (up's count when it killed) at least the event's
    assert all(e["env_steps"] >= at for e, at in zip(summary["chaos"], (600, 1800, 2400), strict=True))
    check_served_again(summary, BACKOFF_S)
    check_nothing_lost(summary)
    # the killed actor's first process (600 steps in: its part is rewritten every 2 s) stays in the
    # summary beside its second, and what it sent before the kill is in the learner
    xavier = [a for a in summary["actors"] if a["actor_id"] == "xavier-0"]
    assert [a["restart"] for a in xavier] == [0, 1] and xavier[0]["running"]  # its last part, written while running
    assert len({a["incarnation"] for a in xavier}) == 2
    assert summary["learner"]["transitions_received_by_stream"][f"xavier-0/{xavier[0]['incarnation']}"] > 0
    assert sum(a["env_steps"] for a in xavier) >= steps  # the second went on for the steps left
    # the learner came back from its replay log (what came after its last checkpoint, if it had one):
    # the replay was not lost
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
        tmp_path, "--policy", policy, "--devices", "orin", "--steps", "1500", "--chaos", "kill:learner@500steps"
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert summary["restarts"]["learner"] == 1
    check_served_again(summary)
    check_nothing_lost(summary)
    assert summary["learner"]["policy"] == policy and summary["learner"]["replay_log"]["recovered_batches"] > 0
