"""Tests for modec.acting.batching.TransitionBatcher: flush by size or delay, numbering, wire validity."""

from __future__ import annotations

import time

import numpy as np
import pytest

from modec.acting.batching import TransitionBatcher
from modec.acting.rollout import StepRecord
from modec.emulation.devices import LatencyBreakdown
from modec.transitions import Column, TransitionSpec
from modec.wire.codec import decode, encode
from modec.wire.models import TransitionBatch

OBS_DIM = 41  # 39 state dims + 2 tasks
SPEC = TransitionSpec.of(OBS_DIM, 4, executed=[Column("module_mask", "bool", (2, 2))])


def batcher_of(size: int, max_delay_s: float, actor_id: str = "orin-0", device: str = "orin") -> TransitionBatcher:
    return TransitionBatcher(SPEC, actor_id, device, "static", size=size, max_delay_s=max_delay_s)


def record(i: int) -> StepRecord:
    """A step whose every field encodes ``i``."""
    obs = np.full(OBS_DIM, i, dtype=np.float32)
    return StepRecord(
        env_step=i,
        task_id=i % 2,
        obs=obs,
        action=np.array([i / 100, -i / 100, 0.5, -0.5], dtype=np.float32),
        reward=float(i) / 10,
        next_obs=obs + 0.5,
        terminated=False,
        truncated=i % 5 == 4,
        success=False,
        constraint_ms=12.0 + i,
        latency=LatencyBreakdown(selection_ms=2.45, adapter_ms=0.5, base_ms=float(i)),
        deadline_miss=i % 3 == 0,
        executed_fraction=0.25 * (i % 5),
        policy_version=i // 4,
        executed={"module_mask": np.array([[True, i % 2 == 0], [i % 3 == 0, True]])},
    )


def test_flush_by_size() -> None:
    batcher = batcher_of(size=4, max_delay_s=3600)
    assert not batcher.due() and len(batcher) == 0
    for i in range(3):
        batcher.add(record(i))
        assert not batcher.due()
    batcher.add(record(3))
    assert batcher.due() and len(batcher) == 4
    batch = batcher.take()
    assert batch is not None and batch.size == 4
    assert len(batcher) == 0 and not batcher.due()


def test_flush_by_delay() -> None:
    batcher = batcher_of(size=1000, max_delay_s=0.02)
    batcher.add(record(0))
    start = time.monotonic()
    deadline = start + 5.0
    while not batcher.due():
        assert time.monotonic() < deadline, "batch never became due"
        time.sleep(0.002)
    assert time.monotonic() - start >= 0.015  # not before the delay
    batch = batcher.take()
    assert batch is not None and batch.size == 1


def test_delay_counts_from_the_oldest_pending_step() -> None:
    batcher = batcher_of(size=1000, max_delay_s=0.05)
    batcher.add(record(0))
    first = time.monotonic()
    while time.monotonic() - first < 0.03:
        time.sleep(0.002)
    batcher.add(record(1))  # a newer step does not restart the clock
    while time.monotonic() - first < 0.05:
        time.sleep(0.002)
    # 0.05 s after the first step, only ~0.02 s after the second: due if the clock is the oldest's
    assert batcher.due()
    assert batcher.take().size == 2
    before = time.monotonic()
    batcher.add(record(2))  # after a take the clock restarts with the next step
    after = time.monotonic()
    # asked for times around the delay after it (not the time of the call: a busy machine may stall
    # longer than the delay in between); on the first step's clock it would be due already
    assert not batcher.due(now=before + 0.04) and batcher.due(now=after + 0.05)


def test_take_on_empty_returns_none_and_keeps_seq() -> None:
    batcher = batcher_of(size=2, max_delay_s=1)
    assert batcher.take() is None
    assert batcher.seq == 0
    batcher.add(record(0))
    assert batcher.take().seq == 0
    assert batcher.take() is None
    batcher.add(record(1))
    assert batcher.take().seq == 1


def test_seq_increments_per_batch() -> None:
    batcher = batcher_of(size=3, max_delay_s=60, actor_id="xavier-2", device="xavier")
    seqs, steps = [], []
    for i in range(10):
        batcher.add(record(i))
        if batcher.due():
            batch = batcher.take()
            seqs.append(batch.seq)
            steps.extend(batch["env_step"].tolist())
    last = batcher.take()
    seqs.append(last.seq)
    steps.extend(last["env_step"].tolist())
    assert seqs == [0, 1, 2, 3]
    assert steps == list(range(10))  # nothing lost or repeated


def test_batch_columns_follow_the_records_and_survive_the_wire() -> None:
    batcher = batcher_of(size=6, max_delay_s=60)
    records = [record(i) for i in range(6)]
    for r in records:
        batcher.add(r)
    before = time.time()
    batch = batcher.take()
    assert (batch.actor_id, batch.device) == ("orin-0", "orin")
    assert before - 1 <= batch.sent_at <= time.time()
    out = decode(encode(batch), TransitionBatch)
    assert out["obs"].shape == (6, OBS_DIM) and out["action"].shape == (6, 4)
    assert out["env_step"].tolist() == list(range(6))
    assert out["task_id"].tolist() == [i % 2 for i in range(6)]
    assert (out["obs"][:, 0] == np.arange(6)).all() and (out["next_obs"][:, 7] == np.arange(6) + 0.5).all()
    assert out["action"].tobytes() == np.stack([r.action for r in records]).tobytes()
    assert out["reward"].tolist() == pytest.approx([i / 10 for i in range(6)])
    assert out["truncated"].tolist() == [i % 5 == 4 for i in range(6)]
    assert not out["terminated"].any()
    assert out["constraint_ms"].tolist() == [12.0 + i for i in range(6)]
    assert out["selection_ms"].tolist() == pytest.approx([2.45] * 6)
    assert out["adapter_ms"].tolist() == pytest.approx([0.5] * 6)
    assert out["base_ms"].tolist() == pytest.approx(list(range(6)))
    assert not out["encoder_ms"].any()
    assert out["module_mask"].tolist() == [r.executed["module_mask"].tolist() for r in records]
    assert out.policy == "static"
    SPEC.check(out.columns)
    assert out["deadline_miss"].tolist() == [i % 3 == 0 for i in range(6)]
    assert out["executed_fraction"].tolist() == [0.25 * (i % 5) for i in range(6)]
    assert out["policy_version"].tolist() == [i // 4 for i in range(6)]


def test_float64_observations_are_cast_to_float32() -> None:
    batcher = batcher_of(size=1, max_delay_s=1)
    r = record(3)
    batcher.add(StepRecord(**{**r.__dict__, "obs": r.obs.astype(np.float64)}))
    batch = batcher.take()
    assert batch["obs"].dtype == np.float32
    decode(encode(batch), TransitionBatch)


@pytest.mark.parametrize(("size", "delay"), [(0, 1.0), (-1, 1.0), (4, 0.0), (4, -1.0)])
def test_bad_settings_raise(size: int, delay: float) -> None:
    with pytest.raises(ValueError):
        batcher_of(size=size, max_delay_s=delay)


def test_a_policy_reporting_other_columns_than_its_spec_is_refused() -> None:
    batcher = batcher_of(size=4, max_delay_s=1)
    r = record(1)
    with pytest.raises(ValueError, match="module_mask"):
        batcher.add(StepRecord(**{**r.__dict__, "executed": {}}))
    for _ in range(4):
        batcher.add(r)
    with pytest.raises(ValueError, match="full"):
        batcher.add(r)
