"""Transitions leave an actor in batches: flushed at ``size`` steps or ``max_delay_s`` seconds."""

from __future__ import annotations

import time

import numpy as np

from modec.rollout import StepRecord
from modec.wire.models import TransitionBatch


class TransitionBatcher:
    """Accumulates StepRecords and turns them into numbered TransitionBatch messages."""

    def __init__(self, actor_id: str, device: str, size: int, max_delay_s: float, incarnation: str = "0") -> None:
        if size < 1 or max_delay_s <= 0:
            raise ValueError("batch size must be >= 1 and max delay > 0")
        self.actor_id, self.device, self.incarnation = actor_id, device, incarnation
        self.size, self.max_delay_s = size, max_delay_s
        self._records: list[StepRecord] = []
        self._first_at = 0.0
        self.seq = 0

    def __len__(self) -> int:
        return len(self._records)

    def add(self, record: StepRecord) -> None:
        if not self._records:
            self._first_at = time.monotonic()
        self._records.append(record)

    def due(self) -> bool:
        """True when the batch is full or its oldest step has waited ``max_delay_s``."""
        return bool(self._records) and (
            len(self._records) >= self.size or time.monotonic() - self._first_at >= self.max_delay_s
        )

    def take(self) -> TransitionBatch | None:
        """The pending steps as one message (None if there are none); the batcher empties."""
        if not self._records:
            return None
        r = self._records
        batch = TransitionBatch(
            actor_id=self.actor_id,
            incarnation=self.incarnation,
            device=self.device,
            seq=self.seq,
            sent_at=time.time(),
            env_step=np.array([x.env_step for x in r], dtype=np.int64),
            task_id=np.array([x.task_id for x in r], dtype=np.int32),
            obs=np.stack([x.obs for x in r]).astype(np.float32, copy=False),
            action=np.stack([x.action for x in r]).astype(np.float32, copy=False),
            reward=np.array([x.reward for x in r], dtype=np.float32),
            next_obs=np.stack([x.next_obs for x in r]).astype(np.float32, copy=False),
            terminated=np.array([x.terminated for x in r], dtype=bool),
            truncated=np.array([x.truncated for x in r], dtype=bool),
            constraint_ms=np.array([x.constraint_ms for x in r], dtype=np.float32),
            latency_ms=np.array([x.latency.total_ms for x in r], dtype=np.float32),
            deadline_miss=np.array([x.deadline_miss for x in r], dtype=bool),
            executed_fraction=np.array([x.executed_fraction for x in r], dtype=np.float32),
            policy_version=np.array([x.policy_version for x in r], dtype=np.int64),
        )
        self._records = []
        self.seq += 1
        return batch
