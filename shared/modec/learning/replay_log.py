"""The learner's replay log: every accepted transition batch, appended the moment it arrives.

A batch is acknowledged to its actor only once it is in this log, so a learner that dies loses
nothing it acknowledged: the restarted learner rebuilds its replay buffer (the newest rows) and its
sequence numbers (what it already holds, so resent batches are dropped as duplicates) from the log,
on top of its last checkpoint. The log is incremental: a batch is written once, as the payload
that arrived (validated msgpack), never rewritten; whole segments are deleted once no checkpoint
still needs them and their rows have left the replay buffer, so the log stays about the size of
the buffer.

Each segment ``<first record>.log`` starts with a header (magic, first record, first row); each
record is a header (magic, payload length, crc32, rows) followed by the payload. A record torn by
a kill mid-write fails its length or crc check and is cut off when the log is opened.

"Persisted" means written to the operating system (it survives the learner process being killed);
``fsync=True`` also survives the machine losing power, at the cost of one fsync per batch.
"""

from __future__ import annotations

import logging
import os
import struct
import zlib
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from modec.errors import ConfigError

log = logging.getLogger(__name__)

SEGMENT = struct.Struct("<4sQQ")  # magic, first record, first row
SEGMENT_MAGIC = b"MRS1"
RECORD = struct.Struct("<4sIII")  # magic, payload length, crc32, rows
RECORD_MAGIC = b"MRL1"
MAX_RECORD_BYTES = 1 << 30


@dataclass
class Segment:
    path: Path
    first_record: int
    first_row: int
    records: int = 0
    rows: int = 0
    size: int = SEGMENT.size  # bytes, header included

    @property
    def end_record(self) -> int:
        return self.first_record + self.records

    @property
    def end_row(self) -> int:
        return self.first_row + self.rows


def _segment_name(first_record: int) -> str:
    return f"{first_record:012d}.log"


class ReplayLog:
    """An append-only, segmented log of transition batches in ``directory``."""

    def __init__(self, directory: str | os.PathLike[str], segment_bytes: int = 32 << 20, fsync: bool = False) -> None:
        if segment_bytes < 1 << 16:
            raise ConfigError(f"replay log segments of {segment_bytes} bytes are too small (at least 64 KiB)")
        self.directory = Path(directory)
        self.segment_bytes, self.fsync = segment_bytes, fsync
        self.directory.mkdir(parents=True, exist_ok=True)
        self.segments: list[Segment] = []
        self._rows: deque[int] = deque()  # rows of every retained record, oldest first
        self.truncated_bytes = 0  # torn tail cut off when opened
        for path in sorted(self.directory.glob("*.log")):
            self._open_segment(path, last=False)
        if self.segments:  # only the newest may end torn: cut it there and append after it
            last = self.segments[-1]
            with last.path.open("r+b") as file:
                actual = file.seek(0, os.SEEK_END)
                if actual != last.size:
                    file.truncate(last.size)
                    self.truncated_bytes = actual - last.size
                    log.warning("%s: cut %d bytes of a torn last record", last.path, self.truncated_bytes)
        self._file: BinaryIO | None = None  # the last segment, open for appending once written to

    # ---------------------------------------------------------------- reading
    def _open_segment(self, path: Path, last: bool) -> None:
        with path.open("rb") as file:
            head = file.read(SEGMENT.size)
            if len(head) < SEGMENT.size or head[:4] != SEGMENT_MAGIC:
                raise ConfigError(f"{path} is not a replay log segment; move it out of {self.directory}")
            _, first_record, first_row = SEGMENT.unpack(head)
            expected = self.segments[-1].end_record if self.segments else first_record
            if first_record != expected:
                raise ConfigError(f"{path} starts at record {first_record}, the log before it ends at {expected}")
            segment = Segment(path, first_record, first_row)
            for _offset, rows, _payload in self._records(file, path, read_payload=False):
                segment.records += 1
                segment.rows += rows
                segment.size = file.tell()
                self._rows.append(rows)
        if self.segments and self.segments[-1].size != self.segments[-1].path.stat().st_size:
            raise ConfigError(f"{self.segments[-1].path} is damaged before its end, and {path} follows it")
        self.segments.append(segment)

    @staticmethod
    def _records(file, path: Path, read_payload: bool) -> Iterator[tuple[int, int, bytes]]:
        """(offset, rows, payload) of each whole record from the file's position; stops at a torn one."""
        while True:
            offset = file.tell()
            head = file.read(RECORD.size)
            if len(head) < RECORD.size:
                return
            magic, length, crc, rows = RECORD.unpack(head)
            if magic != RECORD_MAGIC or length > MAX_RECORD_BYTES:
                return
            payload = file.read(length)
            if len(payload) < length or zlib.crc32(payload) != crc:
                file.seek(offset)
                return
            yield offset, rows, payload if read_payload else b""

    def read(self, from_record: int = 0) -> Iterator[tuple[int, bytes]]:
        """(record index, payload) of every retained record from ``from_record`` on, oldest first."""
        if self._file is not None:
            self._file.flush()
        for segment in self.segments:
            if segment.end_record <= from_record:
                continue
            with segment.path.open("rb") as file:
                file.seek(SEGMENT.size)
                index = segment.first_record
                for _offset, _rows, payload in self._records(file, segment.path, read_payload=True):
                    if index >= segment.end_record:
                        break
                    if index >= from_record:
                        yield index, payload
                    index += 1

    @property
    def first_record(self) -> int:
        return self.segments[0].first_record if self.segments else 0

    @property
    def records(self) -> int:
        """Records ever appended (the index the next one gets)."""
        return self.segments[-1].end_record if self.segments else 0

    @property
    def rows(self) -> int:
        """Rows ever appended."""
        return self.segments[-1].end_row if self.segments else 0

    @property
    def size_bytes(self) -> int:
        return sum(s.size for s in self.segments)

    def start_of_last(self, rows: int) -> int:
        """The first record from which the retained records hold at least ``rows`` rows (or all)."""
        held, index = 0, self.records
        for count in reversed(self._rows):
            if held >= rows:
                break
            held += count
            index -= 1
        return index

    # ---------------------------------------------------------------- writing
    def append(self, payload: bytes, rows: int) -> int:
        """Persist one batch of ``rows`` transitions; return its record index."""
        if len(payload) > MAX_RECORD_BYTES:
            raise ValueError(f"a replay log record holds at most {MAX_RECORD_BYTES} bytes, got {len(payload)}")
        if not self.segments or self.segments[-1].size >= self.segment_bytes:
            self._start_segment()
        segment = self.segments[-1]
        if self._file is None:
            self._file = segment.path.open("ab", buffering=0)
        record = RECORD.pack(RECORD_MAGIC, len(payload), zlib.crc32(payload), rows) + payload
        self._file.write(record)  # unbuffered: in the OS once this returns
        if self.fsync:
            os.fsync(self._file.fileno())
        index = segment.end_record
        segment.records += 1
        segment.rows += rows
        segment.size += len(record)
        self._rows.append(rows)
        return index

    def _start_segment(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        first_record, first_row = self.records, self.rows
        path = self.directory / _segment_name(first_record)
        with path.open("wb") as file:
            file.write(SEGMENT.pack(SEGMENT_MAGIC, first_record, first_row))
            if self.fsync:
                os.fsync(file.fileno())
        self.segments.append(Segment(path, first_record, first_row))

    def retain(self, rows: int, from_record: int) -> int:
        """Delete the oldest whole segments not needed to hold the newest ``rows`` rows nor any
        record from ``from_record`` on (what the oldest kept checkpoint has not seen). Returns how
        many segments were deleted. The segment being written is always kept."""
        keep_from = min(self.start_of_last(rows), from_record)
        deleted = 0
        while len(self.segments) > 1 and self.segments[0].end_record <= keep_from:
            segment = self.segments.pop(0)
            for _ in range(segment.records):
                self._rows.popleft()
            segment.path.unlink()
            deleted += 1
        return deleted

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def audit(replay_log: ReplayLog) -> dict[str, int]:
    """Read the retained log back: its rows, and how many of them were stored twice (the same
    actor incarnation's batch seq, or the same env step of one actor incarnation)."""
    from modec.wire.codec import decode
    from modec.wire.models import TransitionBatch

    batches: set[tuple[str, str, int]] = set()
    steps: dict[tuple[str, str], set[int]] = {}
    rows = duplicate_batches = duplicate_rows = 0
    for _index, payload in replay_log.read(replay_log.first_record):
        batch = decode(payload, TransitionBatch)
        key = (batch.actor_id, batch.incarnation, batch.seq)
        duplicate_batches += key in batches
        batches.add(key)
        seen = steps.setdefault((batch.actor_id, batch.incarnation), set())
        env_steps = batch["env_step"].tolist()
        duplicate_rows += sum(step in seen for step in env_steps)
        seen.update(env_steps)
        rows += batch.size
    return {"audited_rows": rows, "duplicate_batches_stored": duplicate_batches, "duplicates_stored": duplicate_rows}
