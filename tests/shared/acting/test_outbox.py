"""modec.acting.outbox: held until acknowledged, resent go-back-N, bounded with drops counted."""

from __future__ import annotations

import time

import pytest

from modec.acting.outbox import Outbox


def test_acknowledged_batches_are_forgotten() -> None:
    outbox = Outbox(capacity_rows=100)
    for seq in range(4):
        outbox.add(seq, 10, f"b{seq}".encode())
    assert (len(outbox), outbox.rows, outbox.resend_from) == (4, 40, 0)
    assert outbox.ack(2) == 20 and outbox.resend_from == 2
    assert outbox.ack(1) == 0  # acknowledgements are cumulative: an older one changes nothing
    assert outbox.ack(4) == 20 and len(outbox) == 0 and outbox.resend_from == 4


def test_a_resend_sends_everything_held_oldest_first() -> None:
    outbox = Outbox(capacity_rows=100, resend_after_s=0.05)
    for seq in range(3):
        outbox.add(seq, 1, bytes([seq]))
    acked = time.monotonic()
    outbox.ack(1)
    # "not yet" asked for 0.04 s after the acknowledgement, not at the time of the call: a busy
    # machine may stall longer than resend_after_s in between
    assert not outbox.due(now=acked + 0.04)
    time.sleep(0.06)
    assert outbox.due()
    sent: list[bytes] = []
    resent = time.monotonic()
    assert outbox.resend(sent.append) == 2 and sent == [b"\x01", b"\x02"]
    assert not outbox.due(now=resent + 0.04) and outbox.resends == 2  # a resend restarts the wait


def test_past_its_capacity_the_oldest_are_dropped_and_counted() -> None:
    outbox = Outbox(capacity_rows=25)
    for seq in range(5):
        outbox.add(seq, 10, b"x")
    assert (outbox.rows, outbox.dropped_rows, outbox.dropped_batches, outbox.resend_from) == (20, 30, 3, 3)


def test_bad_bounds_are_refused() -> None:
    with pytest.raises(ValueError):
        Outbox(capacity_rows=0)
