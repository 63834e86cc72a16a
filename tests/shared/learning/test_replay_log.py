"""modec.learning.replay_log: appended records read back, a torn tail cut off, segments retained."""

from __future__ import annotations

from pathlib import Path

import pytest

from modec.errors import ConfigError
from modec.learning.replay_log import ReplayLog, audit
from modec.transitions import TransitionSpec
from modec.wire.codec import encode
from modec.wire.models import TransitionBatch

SPEC = TransitionSpec.of(4, 2)


def payload(seq: int, rows: int = 3, incarnation: str = "a", first_step: int | None = None) -> bytes:
    columns = SPEC.allocate(rows)
    columns["env_step"][:] = range(
        first_step if first_step is not None else seq * rows, (first_step or seq * rows) + rows
    )
    batch = TransitionBatch(
        actor_id="orin-0",
        incarnation=incarnation,
        device="orin",
        policy="static",
        seq=seq,
        sent_at=1.0,
        columns=columns,
    )
    return encode(batch)


def test_records_come_back_in_order_after_reopening(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path, segment_bytes=1 << 16)
    payloads = [payload(i) for i in range(200)]
    for p in payloads:
        log.append(p, 3)
    log.close()
    assert len(log.segments) > 1  # small segments: several files
    again = ReplayLog(tmp_path, segment_bytes=1 << 16)
    assert (again.records, again.rows) == (200, 600)
    assert [p for _, p in again.read()] == payloads
    assert [i for i, _ in again.read(150)] == list(range(150, 200))
    assert again.start_of_last(30) == 190 and again.start_of_last(10**6) == 0


def test_a_record_torn_by_a_kill_is_cut_and_appending_goes_on(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path)
    for i in range(3):
        log.append(payload(i), 3)
    log.close()
    segment = log.segments[-1].path
    whole = segment.stat().st_size
    with segment.open("ab") as file:  # half a record: the learner died mid-write
        file.write(payload(3)[:20])
    again = ReplayLog(tmp_path)
    assert again.records == 3 and again.truncated_bytes > 0 and segment.stat().st_size == whole
    again.append(payload(3), 3)
    again.close()
    assert [i for i, _ in ReplayLog(tmp_path).read()] == [0, 1, 2, 3]


def test_a_corrupt_record_ends_the_log_there(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path)
    for i in range(3):
        log.append(payload(i), 3)
    log.close()
    data = bytearray(log.segments[-1].path.read_bytes())
    data[-5] ^= 0xFF  # a flipped byte in the last payload: its crc fails
    log.segments[-1].path.write_bytes(bytes(data))
    assert ReplayLog(tmp_path).records == 2


def test_retain_keeps_the_buffer_and_what_a_checkpoint_has_not_seen(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path, segment_bytes=1 << 16)
    for i in range(400):
        log.append(payload(i), 3)
    segments = len(log.segments)
    assert log.retain(rows=30, from_record=0) == 0  # the checkpoint needs everything
    deleted = log.retain(rows=30, from_record=390)
    assert deleted == segments - 1 and log.first_record <= 390  # the segment being written stays
    assert [i for i, _ in log.read()][-1] == 399
    log.close()
    assert ReplayLog(tmp_path).first_record == log.first_record


def test_a_foreign_file_is_refused_with_its_name(tmp_path: Path) -> None:
    (tmp_path / "000000000000.log").write_bytes(b"not a log at all")
    with pytest.raises(ConfigError, match="not a replay log segment"):
        ReplayLog(tmp_path)


def test_audit_finds_a_batch_stored_twice(tmp_path: Path) -> None:
    log = ReplayLog(tmp_path)
    for i in range(4):
        log.append(payload(i), 3)
    assert audit(log) == {"audited_rows": 12, "duplicate_batches_stored": 0, "duplicates_stored": 0}
    log.append(payload(2), 3)
    log.append(payload(0, incarnation="b"), 3)  # another incarnation's steps are its own
    assert audit(log) == {"audited_rows": 18, "duplicate_batches_stored": 1, "duplicates_stored": 3}
