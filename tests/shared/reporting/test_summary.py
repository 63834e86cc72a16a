"""modec.reporting.summary's accounting of what each actor process sent against what the learner holds."""

from __future__ import annotations

import pytest

from modec.reporting.summary import streams


def part(incarnation: str, sent: int, acked: int, dropped: int = 0, **more) -> dict:
    """The accounting fields of an actor's part (services/actor/service.py's summary)."""
    return {
        "actor_id": "xavier-0",
        "incarnation": incarnation,
        "transitions_sent": sent,
        "transitions_acked": acked,
        "offline_dropped": dropped,
        **more,
    }


def test_a_process_killed_before_its_first_batch_has_no_stream_and_lost_nothing() -> None:
    killed = part("dead0000", sent=0, acked=0, running=True)  # its part as written when it started
    restarted = part("beef0001", sent=3000, acked=3000, restart=1)
    accounts = streams([killed, restarted], {"xavier-0/beef0001": 3000, "orin-0/cafe0002": 3000})
    assert accounts == [
        {"stream": "xavier-0/dead0000", "sent": 0, "acked": 0, "held": 0, "offline_dropped": 0, "lost": 0},
        {"stream": "xavier-0/beef0001", "sent": 3000, "acked": 3000, "held": 3000, "offline_dropped": 0, "lost": 0},
    ]


@pytest.mark.parametrize(
    ("sent", "acked", "dropped", "held", "lost"),
    [
        (64, 64, 0, 0, 64),  # sent and acknowledged, and the learner has none of it: lost
        (128, 64, 0, 64, 64),  # the unacknowledged half died with the killed process
        (128, 0, 64, 64, 0),  # what it dropped itself while the learner was down is counted apart
        (64, 64, 0, 80, 0),  # the learner holds more than the last part says (it is up to 2 s old)
    ],
)
def test_what_a_process_sent_and_the_learner_does_not_hold_is_lost(
    sent: int, acked: int, dropped: int, held: int, lost: int
) -> None:
    by_stream = {"xavier-0/a0": held} if held else {}  # no batch of it arrived: no stream at all
    (account,) = streams([part("a0", sent, acked, dropped)], by_stream)
    assert (account["held"], account["lost"]) == (held, lost)
