"""Transitions arriving at the learner: decoded, checked against the policy's spec and for
gaps and duplicates, counted, measured (transport latency, policy lag), and turned into the
replay's rows. A bad message is counted and dropped with a log line naming the reason."""

from __future__ import annotations

import logging
import time
from collections import Counter, deque

import numpy as np

from modec.devices import device_index
from modec.errors import ConfigError, WireError
from modec.keys import actor_id_of
from modec.transitions import TransitionSpec
from modec.transport import Sample
from modec.wire.codec import decode
from modec.wire.models import TransitionBatch

log = logging.getLogger(__name__)


def stream_of(actor_id: str, incarnation: str) -> str:
    """One actor process's stream of batches: a restarted actor numbers its batches from 0 again."""
    return f"{actor_id}/{incarnation}"


class Ingest:
    """Accepts TransitionBatch payloads; a bad one is counted in ``rejected`` and dropped."""

    def __init__(self, spec: TransitionSpec, policy: str) -> None:
        self.spec, self.policy = spec, policy
        self.received: Counter[str] = Counter()  # transitions per actor, every incarnation
        self.received_by_stream: Counter[str] = Counter()  # per "actor_id/incarnation"
        self.received_by_device: Counter[str] = Counter()
        self.batches: Counter[str] = Counter()
        self.rejected = 0  # transitions refused (an undecodable message counts as one)
        self.messages_rejected = 0
        self.gaps = 0  # batches missing in an actor's sequence
        self.next_seq: dict[str, int] = {}  # per stream
        self.transport_ms: deque[float] = deque(maxlen=100_000)
        self.lag_sum = 0
        self.lag_max = 0
        self.lag_count = 0
        self.first_at: float | None = None  # arrival of the first and the last batch
        self.last_at = 0.0

    def accept(self, sample: Sample, policy_version: int) -> dict[str, np.ndarray] | None:
        """The batch's replay rows (every replay column of the spec), or None if it was dropped."""
        batch: TransitionBatch | None = None
        try:
            batch = decode(sample.payload, TransitionBatch)
            if batch.actor_id != actor_id_of(sample.key):
                raise WireError(f"batch from {batch.actor_id!r} arrived on {sample.key!r}")
            if batch.policy != self.policy:
                raise WireError(
                    f"batch of policy {batch.policy!r} from {batch.actor_id}; this learner trains {self.policy!r}"
                )
            try:
                self.spec.check(batch.columns)
                device_id = device_index(batch.device)
            except (ValueError, ConfigError) as exc:
                raise WireError(
                    f"batch from {batch.actor_id} does not fit the learner's transitions: {exc} "
                    "(do the actors and the learner use the same --tasks, --policy and --net?)"
                ) from exc
            stream = stream_of(batch.actor_id, batch.incarnation)
            expected = self.next_seq.get(stream, 0)
            if batch.seq < expected:
                raise WireError(f"duplicate batch {batch.seq} from {stream} (expected {expected})")
        except WireError as exc:
            self.rejected += batch.size if batch is not None else 1
            self.messages_rejected += 1
            log.warning("dropped a transition message on %s: %s", sample.key, exc)
            return None
        if batch.seq > expected:
            self.gaps += batch.seq - expected
            log.warning(
                "actor %s: %d batches missing before %d",
                batch.actor_id,
                batch.seq - expected,
                batch.seq,
            )
        self.next_seq[stream] = batch.seq + 1
        self.received[batch.actor_id] += batch.size
        self.received_by_stream[stream] += batch.size
        self.received_by_device[batch.device] += batch.size
        self.batches[batch.actor_id] += 1
        arrived = sample.received_at or time.time()
        self.transport_ms.append((arrived - batch.sent_at) * 1e3)
        self.first_at = arrived if self.first_at is None else self.first_at
        self.last_at = arrived
        lag = policy_version - batch["policy_version"]
        self.lag_sum += int(lag.sum())
        self.lag_max = max(self.lag_max, int(lag.max()))
        self.lag_count += batch.size
        return {**batch.columns, "device_id": np.full(batch.size, device_id, dtype=np.int8)}

    @property
    def total(self) -> int:
        return sum(self.received.values())

    def lag_mean(self) -> float:
        return self.lag_sum / self.lag_count if self.lag_count else 0.0

    def transport_percentiles(self) -> dict[str, float]:
        if not self.transport_ms:
            return {"p50": 0.0, "p99": 0.0}
        p50, p99 = np.percentile(np.asarray(self.transport_ms), [50, 99])
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}

    def msgs_per_s(self) -> float:
        """Transition messages per second between the first and the last arrival."""
        n = sum(self.batches.values())
        if self.first_at is None or n < 2 or self.last_at <= self.first_at:
            return 0.0
        return (n - 1) / (self.last_at - self.first_at)
