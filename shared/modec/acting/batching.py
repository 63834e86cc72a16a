"""Transitions leave an actor in batches: flushed at ``size`` steps or ``max_delay_s`` seconds.

Each step is written once, straight into the batch's column arrays (the policy's transition
spec), so a transition is not copied again until it is encoded.
"""

from __future__ import annotations

import time

from modec.acting.rollout import StepRecord
from modec.transitions import TransitionSpec
from modec.wire.models import TransitionBatch


class TransitionBatcher:
    """Accumulates StepRecords and turns them into numbered TransitionBatch messages."""

    def __init__(
        self,
        spec: TransitionSpec,
        actor_id: str,
        device: str,
        policy: str,
        size: int,
        max_delay_s: float,
        incarnation: str = "0",
    ) -> None:
        if size < 1 or max_delay_s <= 0:
            raise ValueError("batch size must be >= 1 and max delay > 0")
        self.spec = spec
        self.actor_id, self.device, self.policy, self.incarnation = actor_id, device, policy, incarnation
        self.size, self.max_delay_s = size, max_delay_s
        self._columns = spec.allocate(size)
        self._executed = spec.executed_names
        self._rows = 0
        self._first_at = 0.0
        self._first_wall = 0.0
        self.seq = 0

    def __len__(self) -> int:
        return self._rows

    def add(self, record: StepRecord) -> None:
        """Write one step into the pending batch (the caller takes it once ``due``)."""
        if self._rows == self.size:
            raise ValueError(f"the batch is full ({self.size} rows): take() it first")
        if not self._rows:
            self._first_at = time.monotonic()
            self._first_wall = time.time()  # for the learner's collect-to-replay latency
        i, c = self._rows, self._columns
        c["env_step"][i] = record.env_step
        c["task_id"][i] = record.task_id
        c["obs"][i] = record.obs
        c["action"][i] = record.action
        c["expert_action"][i] = 0.0 if record.expert_action is None else record.expert_action
        c["expert_acted"][i] = record.expert_acted
        c["reward"][i] = record.reward
        c["next_obs"][i] = record.next_obs
        c["terminated"][i] = record.terminated
        c["truncated"][i] = record.truncated
        c["constraint_ms"][i] = record.constraint_ms
        c["encoder_ms"][i] = record.latency.encoder_ms
        c["selection_ms"][i] = record.latency.selection_ms
        c["adapter_ms"][i] = record.latency.adapter_ms
        c["base_ms"][i] = record.latency.base_ms
        c["deadline_miss"][i] = record.deadline_miss
        c["executed_fraction"][i] = record.executed_fraction
        c["policy_version"][i] = record.policy_version
        if record.executed.keys() != self._executed:
            raise ValueError(f"the policy reported {sorted(record.executed)}, its spec has {sorted(self._executed)}")
        for name, value in record.executed.items():
            c[name][i] = value
        self._rows += 1

    def due(self, now: float | None = None) -> bool:
        """True when the batch is full or its oldest step has waited ``max_delay_s`` (until ``now``,
        monotonic; default: the time of the call)."""
        now = time.monotonic() if now is None else now
        return bool(self._rows) and (self._rows >= self.size or now - self._first_at >= self.max_delay_s)

    def take(self, resend_from: int = 0) -> TransitionBatch | None:
        """The pending steps as one message (None if there are none); the batcher empties.

        ``resend_from``: the oldest seq its actor still holds (:mod:`modec.acting.outbox`)."""
        if not self._rows:
            return None
        n = self._rows
        batch = TransitionBatch(
            actor_id=self.actor_id,
            incarnation=self.incarnation,
            device=self.device,
            policy=self.policy,
            seq=self.seq,
            resend_from=min(resend_from, self.seq),
            sent_at=time.time(),
            collected_at=self._first_wall,
            columns={name: array[:n].copy() for name, array in self._columns.items()},
        )
        self._rows = 0
        self.seq += 1
        return batch
