"""Transitions arriving at the learner: decoded, checked against the policy's spec and for
gaps and duplicates, counted, measured (transport latency, policy lag), and turned into the
replay's rows. A bad message is counted and dropped with a log line naming the reason."""

from __future__ import annotations

import logging
import time
from collections import Counter, deque

import numpy as np

from modec.emulation.devices import device_index
from modec.errors import ConfigError, WireError
from modec.transitions import TransitionSpec
from modec.wire.codec import decode
from modec.wire.keys import actor_id_of
from modec.wire.models import TransitionBatch
from modec.wire.transport import Sample

log = logging.getLogger(__name__)

WARMUP_S = 5.0  # arrivals this long after the first are the steady state (transport latency)


def stream_of(actor_id: str, incarnation: str) -> str:
    """One actor process's stream of batches: a restarted actor numbers its batches from 0 again."""
    return f"{actor_id}/{incarnation}"


def replay_rows(batch: TransitionBatch) -> dict[str, np.ndarray]:
    """A batch's replay rows: its wire columns and the device it came from."""
    device_id = device_index(batch.device)
    return {**batch.columns, "device_id": np.full(batch.size, device_id, dtype=np.int8)}


class Ingest:
    """Accepts TransitionBatch payloads; a bad one is counted in ``rejected`` and dropped."""

    def __init__(self, spec: TransitionSpec, policy: str) -> None:
        self.spec, self.policy = spec, policy
        self.received: Counter[str] = Counter()  # transitions per actor, every incarnation
        self.received_by_stream: Counter[str] = Counter()  # per "actor_id/incarnation"
        self.received_by_device: Counter[str] = Counter()
        self.received_by_task: Counter[str] = Counter()  # task id (as a string, JSON's key) -> rows
        self.received_by_device_task: Counter[str] = Counter()  # "<device>/<task id>" -> rows
        self.batches: Counter[str] = Counter()
        self.rejected = 0  # transitions refused (an undecodable message counts as one)
        self.messages_rejected = 0
        self.skipped_batches = 0  # batches an actor dropped before they were acknowledged
        self.duplicate_batches = 0  # dropped: already stored (resends, replays)
        self.duplicate_rows = 0
        self.out_of_order = 0  # dropped: ahead of the stream's next seq (resent later)
        self.last_stream: str | None = None  # stream of the last well-formed batch, taken or not
        self.next_seq: dict[str, int] = {}  # per stream
        self.transport_ms: deque[float] = deque(maxlen=100_000)
        # the same, only for batches that arrived WARMUP_S after the first: a run's first seconds
        # (every process starting at once) hold most of its worst latencies
        self.transport_steady_ms: deque[float] = deque(maxlen=100_000)
        # the oldest row's collection to the batch's arrival in the replay: batching wait,
        # transport and the learner's queue (``stored`` is told when the rows are in)
        self.collect_to_replay_ms: deque[float] = deque(maxlen=100_000)
        self._collected_at: float | None = None
        self.lag_sum = 0
        self.lag_max = 0
        self.lag_count = 0
        self.first_at: float | None = None  # arrival of the first and the last batch
        self.last_at = 0.0

    def accept(self, sample: Sample, policy_version: int) -> dict[str, np.ndarray] | None:
        """The batch's replay rows (every replay column of the spec), or None if it was dropped.

        A batch is taken only in its stream's order: one already held (a resend, or a replay) is
        dropped as a duplicate, one ahead of the next expected seq is dropped as out of order
        (its actor resends from the first unacknowledged one). ``resend_from`` moves the
        expected seq past batches the actor dropped and will never send.
        """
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
                device_index(batch.device)
            except (ValueError, ConfigError) as exc:
                raise WireError(
                    f"batch from {batch.actor_id} does not fit the learner's transitions: {exc} "
                    "(do the actors and the learner use the same --tasks, --policy and --net?)"
                ) from exc
        except WireError as exc:
            self.rejected += batch.size if batch is not None else 1
            self.messages_rejected += 1
            log.warning("dropped a transition message on %s: %s", sample.key, exc)
            return None
        stream = stream_of(batch.actor_id, batch.incarnation)
        self.last_stream = stream
        expected = self.next_seq.get(stream, 0)
        if batch.resend_from > expected:
            self.skipped_batches += batch.resend_from - expected
            log.warning(
                "%s: batches %d to %d were dropped by the actor (its buffer was full); going on from %d",
                stream,
                expected,
                batch.resend_from - 1,
                batch.resend_from,
            )
            expected = self.next_seq[stream] = batch.resend_from
        if batch.seq != expected:
            duplicate = batch.seq < expected
            if duplicate:
                self.duplicate_batches += 1
                self.duplicate_rows += batch.size
            else:
                self.out_of_order += 1
            log.info(
                "dropped batch %d from %s: %s (expected %d)",
                batch.seq,
                stream,
                "already stored" if duplicate else "out of order, to be resent",
                expected,
            )
            return None
        rows = self.count(batch)
        arrived = sample.received_at or time.time()
        self.transport_ms.append((arrived - batch.sent_at) * 1e3)
        self._collected_at = batch.collected_at
        self.first_at = arrived if self.first_at is None else self.first_at
        if arrived - self.first_at >= WARMUP_S:
            self.transport_steady_ms.append(self.transport_ms[-1])
        self.last_at = arrived
        lag = policy_version - batch["policy_version"]
        self.lag_sum += int(lag.sum())
        self.lag_max = max(self.lag_max, int(lag.max()))
        self.lag_count += batch.size
        return rows

    def count(self, batch: TransitionBatch) -> dict[str, np.ndarray]:
        """Count a batch taken in its stream's order (arrived, or read back from the replay log);
        return its replay rows."""
        stream = stream_of(batch.actor_id, batch.incarnation)
        self.next_seq[stream] = batch.seq + 1
        self.received[batch.actor_id] += batch.size
        self.received_by_stream[stream] += batch.size
        self.received_by_device[batch.device] += batch.size
        tasks, counts = np.unique(batch["task_id"], return_counts=True)
        for task, count in zip(tasks.tolist(), counts.tolist(), strict=True):
            self.received_by_task[str(task)] += count
            self.received_by_device_task[f"{batch.device}/{task}"] += count
        self.batches[batch.actor_id] += 1
        return replay_rows(batch)

    def restore(self, payload: bytes) -> dict[str, np.ndarray]:
        """Count a batch read back from the replay log (it was checked when it arrived)."""
        return self.count(decode(payload, TransitionBatch))

    def counters(self) -> dict:
        """What a checkpoint keeps of the counting (the rest is rebuilt from the replay log)."""
        return {
            "received": dict(self.received),
            "received_by_stream": dict(self.received_by_stream),
            "received_by_device": dict(self.received_by_device),
            "received_by_task": dict(self.received_by_task),
            "received_by_device_task": dict(self.received_by_device_task),
            "batches": dict(self.batches),
            "next_seq": dict(self.next_seq),
        }

    def load_counters(self, counters: dict) -> None:
        names = ("received", "received_by_stream", "received_by_device", "received_by_task", "received_by_device_task")
        for name in (*names, "batches"):
            getattr(self, name).update(counters.get(name, {}))
        self.next_seq.update(counters.get("next_seq", {}))

    @property
    def total(self) -> int:
        return sum(self.received.values())

    def lag_mean(self) -> float:
        return self.lag_sum / self.lag_count if self.lag_count else 0.0

    def stored(self, at: float) -> None:
        """The rows of the batch ``accept`` returned last are in the replay, at unix time ``at``."""
        if self._collected_at is not None:
            self.collect_to_replay_ms.append(max(0.0, (at - self._collected_at) * 1e3))
            self._collected_at = None

    def transport_percentiles(self) -> dict[str, float]:
        return _percentiles(self.transport_ms)

    def transport_steady_percentiles(self) -> dict[str, float]:
        """Publish-to-receive after the first ``WARMUP_S`` seconds of arrivals."""
        return _percentiles(self.transport_steady_ms)

    def collect_to_replay_percentiles(self) -> dict[str, float]:
        return _percentiles(self.collect_to_replay_ms)

    def msgs_per_s(self) -> float:
        """Transition messages per second between the first and the last arrival."""
        n = sum(self.batches.values())
        if self.first_at is None or n < 2 or self.last_at <= self.first_at:
            return 0.0
        return (n - 1) / (self.last_at - self.first_at)


def _percentiles(values: deque[float]) -> dict[str, float]:
    if not values:
        return {"p50": 0.0, "p99": 0.0}
    p50, p99 = np.percentile(np.asarray(values), [50, 99])
    return {"p50": round(float(p50), 3), "p99": round(float(p99), 3)}
