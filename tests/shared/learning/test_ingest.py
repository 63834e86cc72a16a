"""modec.learning.ingest.Ingest without processes: the spec check, gaps, duplicates, lag, counts."""

from __future__ import annotations

import numpy as np
import pytest

from modec.emulation.devices import device_index
from modec.learning.ingest import Ingest, stream_of
from modec.transitions import Column, TransitionSpec
from modec.wire.codec import encode
from modec.wire.keys import Keys
from modec.wire.models import TransitionBatch
from modec.wire.transport import Sample

OBS_DIM, ACTION_DIM, ROWS = 41, 4, 5
SPEC = TransitionSpec.of(OBS_DIM, ACTION_DIM, executed=[Column("module_mask", "bool", (2, 2))])
KEYS = Keys("ingest")


def sample(
    seq: int, actor_id: str = "orin-0", incarnation: str = "a", key_actor: str | None = None, resend_from: int = 0, **kw
) -> Sample:
    columns = SPEC.allocate(ROWS)
    columns["policy_version"][:] = kw.pop("policy_version", 0)
    columns.update(kw.pop("columns", {}))
    batch = TransitionBatch(
        actor_id=actor_id,
        incarnation=incarnation,
        device=kw.pop("device", "orin"),
        policy=kw.pop("policy", "static"),
        seq=seq,
        resend_from=resend_from,
        sent_at=kw.pop("sent_at", 100.0),
        collected_at=kw.pop("collected_at", None),
        columns=columns,
    )
    return Sample(KEYS.transitions(key_actor or actor_id), encode(batch), received_at=kw.pop("received_at", 100.002))


@pytest.fixture
def ingest() -> Ingest:
    return Ingest(SPEC, "static")


def test_accepted_rows_carry_every_replay_column(ingest: Ingest) -> None:
    rows = ingest.accept(sample(0, device="xavier"), policy_version=0)
    assert rows is not None and set(rows) == {c.name for c in SPEC.replay}
    assert rows["device_id"].tolist() == [device_index("xavier")] * ROWS
    assert ingest.total == ROWS and ingest.received_by_stream[stream_of("orin-0", "a")] == ROWS
    assert ingest.transport_percentiles()["p50"] == pytest.approx(2.0, abs=0.01)


def test_a_stream_is_taken_in_order_duplicates_and_batches_ahead_dropped(
    ingest: Ingest, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level("INFO", "modec.learning.ingest")  # resends are expected: info, not warnings
    assert ingest.accept(sample(0), 0) is not None
    assert ingest.accept(sample(3), 0) is None  # 1 and 2 not here yet: the actor resends from 1
    assert ingest.out_of_order == 1 and "out of order" in caplog.text
    assert ingest.accept(sample(1), 0) is not None
    assert ingest.accept(sample(1), 0) is None  # a resend of what is stored is not stored twice
    assert ingest.accept(sample(0), 0) is None
    assert (ingest.duplicate_batches, ingest.duplicate_rows) == (2, 2 * ROWS) and "already stored" in caplog.text
    assert ingest.accept(sample(2), 0) is not None and ingest.accept(sample(3), 0) is not None
    assert (ingest.total, ingest.rejected, ingest.messages_rejected) == (4 * ROWS, 0, 0)
    # a restarted actor is a new stream: its batch 0 is welcome
    assert ingest.accept(sample(0, incarnation="b"), 0) is not None
    assert ingest.received["orin-0"] == 5 * ROWS


def test_batches_the_actor_dropped_are_skipped_not_waited_for(ingest: Ingest) -> None:
    assert ingest.accept(sample(0), 0) is not None
    # the actor's buffer overflowed while the learner was away: 1 to 4 are gone for good
    assert ingest.accept(sample(5, resend_from=5), 0) is not None
    assert ingest.skipped_batches == 4 and ingest.next_seq[stream_of("orin-0", "a")] == 6
    assert ingest.accept(sample(6, resend_from=2), 0) is not None  # a stale resend_from changes nothing


def test_counters_restore_from_a_checkpoint_and_the_log(ingest: Ingest) -> None:
    payloads = [sample(i).payload for i in range(3)]
    for i in range(2):
        ingest.accept(sample(i), 0)
    restored = Ingest(SPEC, "static")
    restored.load_counters(ingest.counters())
    rows = restored.restore(payloads[2])  # logged after the checkpoint
    assert len(rows["reward"]) == ROWS and restored.total == 3 * ROWS
    assert restored.accept(sample(1), 0) is None and restored.duplicate_batches == 1
    assert restored.accept(sample(3), 0) is not None


def test_lag_is_the_learners_version_less_the_actors(ingest: Ingest) -> None:
    ingest.accept(sample(0, policy_version=3), policy_version=5)
    ingest.accept(sample(1, policy_version=5), policy_version=5)
    assert ingest.lag_max == 2 and ingest.lag_mean() == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("kwargs", "reason"),
    [
        ({"key_actor": "xavier-0"}, "arrived on"),
        ({"policy": "modec"}, "this learner trains 'static'"),
        ({"device": "tpu"}, "unknown device"),
        ({"columns": {"module_mask": np.ones((ROWS, 4, 4), dtype=bool)}}, "module_mask has shape"),
        ({"columns": {"obs": np.zeros((ROWS, OBS_DIM + 1), dtype=np.float32)}}, "same --tasks"),
    ],
)
def test_a_batch_that_does_not_fit_is_counted_and_dropped_with_its_reason(
    ingest: Ingest, kwargs: dict, reason: str, caplog: pytest.LogCaptureFixture
) -> None:
    assert ingest.accept(sample(0, **kwargs), 0) is None
    assert (ingest.total, ingest.rejected, ingest.messages_rejected) == (0, ROWS, 1)
    assert reason in caplog.text


def test_undecodable_bytes_count_as_one(ingest: Ingest) -> None:
    assert ingest.accept(Sample(KEYS.transitions("orin-0"), b"\x00garbage"), 0) is None
    assert (ingest.rejected, ingest.messages_rejected) == (1, 1)


def test_latencies_after_the_warm_up_and_from_collection_to_the_replay(ingest: Ingest) -> None:
    from modec.learning.ingest import WARMUP_S

    # (sent, arrived): 50 ms in the run's first second, 1 ms and 3 ms once it is warm
    arrivals = [(100.0, 100.05), (100.1 + WARMUP_S, 100.101 + WARMUP_S), (101.0 + WARMUP_S, 101.003 + WARMUP_S)]
    for seq, (sent, arrived) in enumerate(arrivals):
        assert ingest.accept(sample(seq, sent_at=sent, received_at=arrived, collected_at=sent - 0.02), 0) is not None
        ingest.stored(arrived + 0.01)  # in the replay 10 ms after it arrived
    assert ingest.transport_percentiles()["p99"] > 45.0  # the warm-up one counts here
    steady = ingest.transport_steady_percentiles()
    assert steady["p50"] == pytest.approx(2.0, abs=0.01) and steady["p99"] < 3.01
    # collected 20 ms before sending: 20 + transport + 10 ms, i.e. 80, 31 and 33 ms
    assert ingest.collect_to_replay_percentiles()["p50"] == pytest.approx(33.0, abs=0.01)


def test_collect_to_replay_is_not_counted_for_a_batch_without_its_collection_time(ingest: Ingest) -> None:
    assert ingest.accept(sample(0), 0) is not None  # an older actor: no collected_at
    ingest.stored(100.01)
    assert ingest.collect_to_replay_percentiles() == {"p50": 0.0, "p99": 0.0}
