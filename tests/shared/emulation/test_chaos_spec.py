"""modec.emulation.chaos: the --chaos spec and the restart back-off; modec up's count of the steps a
kill in steps waits for."""

from __future__ import annotations

import pytest

from modec.emulation.chaos import ChaosEvent, backoff_s, parse_chaos
from modec.errors import ConfigError
from modec.reporting.progress import FleetProgress
from modec.wire.codec import encode
from modec.wire.models import ActorStats
from modec.wire.transport import Sample

PROCESSES = ["budget", "learner", "orin-0", "xavier-0"]


def test_a_spec_gives_its_events_in_time_order() -> None:
    events = parse_chaos("kill:learner@40, kill:xavier-0@20,kill:budget@60.5", PROCESSES)
    assert events == [
        ChaosEvent("kill", "xavier-0", 20.0),
        ChaosEvent("kill", "learner", 40.0),
        ChaosEvent("kill", "budget", 60.5),
    ]
    assert str(events[0]) == "kill:xavier-0@20" and parse_chaos("", PROCESSES) == []


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("kill:nano-0@10", "no process 'nano-0'"),
        ("stop:learner@10", "unknown action 'stop'"),
        ("kill:learner", "must look like"),
        ("kill:learner@-3", "must look like"),
        ("kill:learner@0", "> 0 seconds"),
        ("kill:learner@0steps", "whole number > 0"),
        ("kill:learner@2.5steps", "whole number > 0"),
        ("kill:learner@5min", "must look like"),
    ],
)
def test_a_bad_entry_is_named(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_chaos(spec, PROCESSES)


def test_a_kill_in_steps_is_due_once_they_are_taken_whatever_the_time() -> None:
    events = parse_chaos("kill:learner@1800steps,kill:xavier-0@600steps,kill:budget@30s", PROCESSES)
    assert events == [
        ChaosEvent("kill", "budget", 30.0),
        ChaosEvent("kill", "xavier-0", None, 600),
        ChaosEvent("kill", "learner", None, 1800),
    ]
    assert [str(e) for e in events] == ["kill:budget@30", "kill:xavier-0@600steps", "kill:learner@1800steps"]
    budget, xavier, _ = events
    assert not budget.due(29.9, steps=10**6) and budget.due(30.0, steps=0)
    assert not xavier.due(10**6, steps=599) and xavier.due(0.0, steps=600)


def stats(actor_id: str, incarnation: str, env_step: int) -> Sample:
    message = ActorStats(
        actor_id=actor_id,
        incarnation=incarnation,
        device=actor_id.split("-")[0],
        env_step=env_step,
        target_env_steps=3000,
        episodes=0,
        transitions_sent=env_step,
        deadline_misses=0,
        budget_default_steps=0,
        policy_version=0,
        success_rate=0.0,
    )
    return Sample(f"modec/run/actor/{actor_id}/stats", encode(message))


def test_up_counts_an_actors_steps_over_its_processes_and_the_runs_over_its_actors() -> None:
    progress = FleetProgress(["orin-0", "xavier-0"])
    events = parse_chaos("kill:xavier-0@600steps,kill:learner@1500steps", PROCESSES)
    progress.take([stats("orin-0", "a", 400), stats("xavier-0", "b", 500), stats("xavier-0", "b", 450)], [])
    assert (progress.steps("xavier-0"), progress.steps()) == (500, 900)  # a late, older report counts nothing
    assert not any(progress.due(e, 1000.0) for e in events)
    # xavier-0 killed at 500 and restarted: its new process counts from 0, its first one's 500 stay
    progress.take([stats("xavier-0", "c", 100), stats("orin-0", "a", 700)], [])
    assert (progress.steps("xavier-0"), progress.steps()) == (600, 1300)
    assert [progress.due(e, 0.0) for e in events] == [True, False]
    progress.take([stats("orin-0", "a", 800), stats("fuzz-0", "d", 10**6)], [])  # not an actor of the run
    assert progress.steps() == 1400 and not progress.due(events[1], 0.0)
    progress.take([stats("xavier-0", "c", 200)], [])
    assert progress.due(events[1], 0.0)


def test_backoff_doubles_up_to_its_cap() -> None:
    assert [backoff_s(n) for n in (1, 2, 3, 6, 10)] == [0.5, 1.0, 2.0, 10.0, 10.0]
    assert [backoff_s(n, 3.0) for n in (1, 2, 3)] == [3.0, 6.0, 10.0]
    assert [backoff_s(n, 20.0) for n in (1, 2)] == [20.0, 20.0]  # a first wait past the cap is the cap
