"""An actor's sent but unacknowledged transition batches: resent until the learner persists them.

The learner acknowledges cumulatively (every batch below ``acked_seq`` is in its replay log), so
the outbox is go-back-N: on a resend it sends every batch it holds, oldest first, and the learner
drops the ones it already has as duplicates. The outbox is bounded in rows: while the learner is
down an actor keeps acting into it, and past the bound the oldest batches are dropped and counted
(``dropped_rows``); a batch's ``resend_from`` then tells the learner that the seqs below it will
never come, so it does not wait for them.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

MARGIN_ROWS = 2048  # unacknowledged rows held beyond --offline-steps (a grant in flight, a slow ack)


def outbox_capacity(offline_steps: int) -> int:
    """Rows an actor's outbox holds: what it may collect offline, plus :data:`MARGIN_ROWS`."""
    return offline_steps + MARGIN_ROWS


@dataclass(frozen=True)
class Pending:
    seq: int
    rows: int
    payload: bytes
    sent_at: float  # monotonic time of the last send


class Outbox:
    """Batches in flight, oldest first; ``capacity_rows`` bounds what it holds."""

    def __init__(self, capacity_rows: int, resend_after_s: float = 5.0) -> None:
        if capacity_rows < 1 or resend_after_s <= 0:
            raise ValueError("capacity_rows must be >= 1 and resend_after_s > 0")
        self.capacity_rows, self.resend_after_s = capacity_rows, resend_after_s
        self._pending: deque[Pending] = deque()
        self.rows = 0
        self.acked_seq = 0  # every seq below it is persisted by the learner
        self.dropped_rows = 0  # sent, never acknowledged, dropped to stay within capacity
        self.dropped_batches = 0
        self.resends = 0  # batches sent again
        self._last_progress = time.monotonic()

    def __len__(self) -> int:
        return len(self._pending)

    @property
    def resend_from(self) -> int:
        """The oldest seq still held (the next seq when empty)."""
        return self._pending[0].seq if self._pending else self.acked_seq

    def add(self, seq: int, rows: int, payload: bytes) -> None:
        """Hold a batch just sent; drop the oldest ones past the capacity (counted)."""
        if not self._pending:
            self._last_progress = time.monotonic()
        self._pending.append(Pending(seq, rows, payload, time.monotonic()))
        self.rows += rows
        while self.rows > self.capacity_rows and len(self._pending) > 1:
            dropped = self._pending.popleft()
            self.rows -= dropped.rows
            self.dropped_rows += dropped.rows
            self.dropped_batches += 1

    def ack(self, acked_seq: int) -> int:
        """Forget every batch below ``acked_seq``; return the rows newly acknowledged."""
        if acked_seq <= self.acked_seq:
            return 0
        self.acked_seq = acked_seq
        freed = 0
        while self._pending and self._pending[0].seq < acked_seq:
            freed += self._pending.popleft().rows
        self.rows -= freed
        self._last_progress = time.monotonic()
        return freed

    def due(self, now: float | None = None) -> bool:
        """True when batches are held and no acknowledgement came for ``resend_after_s``."""
        now = time.monotonic() if now is None else now
        return bool(self._pending) and now - self._last_progress >= self.resend_after_s

    def resend(self, send: Callable[[bytes], None]) -> int:
        """Send every held batch again, oldest first; return how many."""
        for pending in self._pending:
            send(pending.payload)
        self.resends += len(self._pending)
        self._last_progress = time.monotonic()
        return len(self._pending)
