"""modec.emulation.chaos: the --chaos spec and the restart back-off."""

from __future__ import annotations

import pytest

from modec.emulation.chaos import ChaosEvent, backoff_s, parse_chaos
from modec.errors import ConfigError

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
    ],
)
def test_a_bad_entry_is_named(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_chaos(spec, PROCESSES)


def test_backoff_doubles_up_to_its_cap() -> None:
    assert [backoff_s(n) for n in (1, 2, 3, 6, 10)] == [0.5, 1.0, 2.0, 10.0, 10.0]
