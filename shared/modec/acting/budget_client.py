"""The actor's side of the budget service: prefetched constraint samples, a counted fallback."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

from modec.wire.codec import decode_or_none, encode
from modec.wire.keys import Keys
from modec.wire.models import BudgetChunk, BudgetRequest
from modec.wire.transport import Transport

log = logging.getLogger(__name__)


class BudgetClient:
    """Hands out one constraint per step (or per episode), asking ahead for more samples.

    Until the budget service has answered, ``default_ms`` is used and every such step is counted
    in ``default_steps``. Requests are asynchronous: the step loop never waits on the network.
    """

    def __init__(
        self,
        transport: Transport,
        keys: Keys,
        actor_id: str,
        device: str,
        full_latency_ms: float,
        default_ms: float,
        chunk: int = 512,
        request_timeout_s: float = 2.0,
    ) -> None:
        self._transport, self._key = transport, keys.budget(actor_id)
        self.actor_id, self.device = actor_id, device
        self.full_latency_ms, self.default_ms = full_latency_ms, default_ms
        self.chunk, self.request_timeout_s = chunk, request_timeout_s
        self._samples: deque[float] = deque()
        self._lock = threading.Lock()
        self._next_seq = 0  # first sequence number not yet received
        self._requested_at: float | None = None
        self.resample: str | None = None  # learnt from the first chunk
        self.preset: str | None = None
        self.received = 0
        self.rejected = 0
        self.stale = 0  # answers to a request already answered (retries)
        self.default_steps = 0
        self._current: dict[int, tuple[float, bool]] = {}  # per lane: the episode's constraint, a default?

    def prefetch(self, wait_s: float = 0.0) -> bool:
        """Ask for samples now; wait up to ``wait_s`` for them. True if samples are available."""
        self._request()
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._samples:
                    return True
            time.sleep(0.005)
        with self._lock:
            return bool(self._samples)

    def next(self, episode_start: bool, lane: int = 0) -> float:
        """The constraint (ms) for the coming step (of ``lane``: episodes run side by side, each
        holding its own constraint when the spec draws one per episode)."""
        current = self._current.get(lane)
        if self.resample == "episode" and not episode_start and current is not None:
            self.default_steps += int(current[1])
            return current[0]
        with self._lock:
            value = self._samples.popleft() if self._samples else None
            low = len(self._samples) < self.chunk // 2
        if low:
            self._request()
        if value is None:
            self.default_steps += 1
            self._current[lane] = (self.default_ms, True)
            return self.default_ms
        self._current[lane] = (value, False)
        return value

    def _request(self) -> None:
        now = time.monotonic()
        with self._lock:
            if self._requested_at is not None and now - self._requested_at < self.request_timeout_s:
                return
            self._requested_at = now
            start = self._next_seq
        request = BudgetRequest(
            actor_id=self.actor_id,
            device=self.device,
            start_seq=start,
            count=self.chunk,
            full_latency_ms=self.full_latency_ms,
        )
        self._transport.request(self._key, encode(request), self._on_reply, self.request_timeout_s)

    def _on_reply(self, payload: bytes) -> None:  # runs on a transport thread: no blocking calls
        chunk = decode_or_none(payload, BudgetChunk, self._key)
        if chunk is None:
            self.rejected += 1
            return
        with self._lock:
            if chunk.actor_id != self.actor_id:
                self.rejected += 1
                log.warning("dropped constraints for %r on %s (this is %s)", chunk.actor_id, self._key, self.actor_id)
                return
            if chunk.start_seq != self._next_seq:
                self.stale += 1
                log.info("dropped constraints from %d on %s: expected %d", chunk.start_seq, self._key, self._next_seq)
                return  # a late duplicate of a retried request
            self._samples.extend(float(v) for v in chunk.constraints_ms)
            self._next_seq += int(chunk.constraints_ms.size)
            self.received += int(chunk.constraints_ms.size)
            self.resample, self.preset = chunk.resample, chunk.preset
            self._requested_at = None
