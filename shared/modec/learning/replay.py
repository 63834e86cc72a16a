"""A uniform replay buffer over a policy's transition columns: numpy ring storage, seeded
sampling, atomic save and load.

It stores every replay column of the policy's :class:`~modec.transitions.TransitionSpec`
(the constraint, latency components, miss flag and what was executed included), and a schedule
samples the columns it needs. Rows are per sample: a minibatch's masks are each row's own.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping

import numpy as np
import torch

from modec.emulation.devices import device_index
from modec.errors import ConfigError
from modec.files import atomic_write
from modec.transitions import LATENCY_COLUMNS, TransitionSpec

FORMAT_VERSION = 2


class ReplayBuffer:
    """The last ``capacity`` transitions, oldest overwritten first, sampled uniformly.

    ``terminated`` and ``truncated`` are stored apart: a truncated episode (time limit) still
    bootstraps from ``next_obs``, so SAC reads only ``terminated``.
    """

    def __init__(self, spec: TransitionSpec, capacity: int, seed: int) -> None:
        if capacity < 1:
            raise ConfigError(f"replay capacity {capacity} must be >= 1")
        self.spec, self.capacity = spec, capacity
        self.storage = spec.allocate(capacity, spec.replay)
        self.rng = np.random.default_rng(seed)
        self.pos = 0  # row the next transition goes to
        self.size = 0  # filled rows
        self.total_added = 0  # transitions ever added, overwritten ones included

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, name: str) -> np.ndarray:
        """The filled rows of one column, oldest first (a copy)."""
        column = self.storage[name]
        if self.size < self.capacity:
            return column[: self.size].copy()
        return np.concatenate([column[self.pos :], column[: self.pos]])

    def add(self, columns: Mapping[str, np.ndarray]) -> None:
        """Append n consecutive transitions (row i of every column is one); n may exceed capacity.

        ``columns`` holds every replay column of the spec, each with its dtype and row shape.
        """
        missing = [c.name for c in self.spec.replay if c.name not in columns]
        if missing:
            raise ValueError(f"add: columns {missing} are missing")
        n = len(columns["reward"])
        for c in self.spec.replay:
            if np.shape(columns[c.name]) != (n, *c.shape):
                raise ValueError(f"add: {c.name} has shape {np.shape(columns[c.name])}, need {(n, *c.shape)}")
        if n == 0:
            return
        # Of a batch larger than the buffer only the last `capacity` rows would survive anyway.
        keep = min(n, self.capacity)
        rows = (self.pos + n - keep + np.arange(keep)) % self.capacity
        for name, storage in self.storage.items():
            storage[rows] = columns[name][n - keep :]
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self.total_added += n

    def sample(self, n: int, columns: Iterable[str] | None = None) -> dict[str, torch.Tensor]:
        """n rows drawn uniformly with replacement from the filled rows, as tensors.

        ``columns`` names the replay columns wanted (default: all of them).
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        names = list(self.storage) if columns is None else list(columns)
        unknown = [name for name in names if name not in self.storage]
        if unknown:
            raise ValueError(f"the replay has no columns {unknown}; it has {list(self.storage)}")
        rows = self.rng.integers(0, self.size, size=n)
        # Fancy indexing copies, so the tensors never alias the ring storage.
        return {name: torch.from_numpy(self.storage[name][rows]) for name in names}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the filled rows, write position and sampler state to one .npz file, atomically."""
        header = {
            "format": FORMAT_VERSION,
            "capacity": self.capacity,
            "columns": {c.name: [c.dtype, list(c.shape)] for c in self.spec.replay},
            "pos": self.pos,
            "size": self.size,
            "total_added": self.total_added,
            "rng": self.rng.bit_generator.state,
        }
        arrays = {name: storage[: self.size] for name, storage in self.storage.items()}
        header_array = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        # allow_pickle given (its default), so no column can be taken for it
        atomic_write(path, lambda file: np.savez(file, header=header_array, allow_pickle=True, **arrays))

    def load(self, path: str | os.PathLike[str]) -> None:
        """Replace this buffer's contents with a file written by ``save``.

        Raises ConfigError if the file was written by a buffer of another capacity or columns.
        """
        with np.load(path, allow_pickle=False) as data:
            if "header" not in data.files:
                raise ConfigError(f"{path} is not a replay buffer file: it has no header")
            header = json.loads(data["header"].tobytes())
            if header.get("format") != FORMAT_VERSION:
                raise ConfigError(f"{path}: replay format {header.get('format')}, need {FORMAT_VERSION}")
            ours = {c.name: [c.dtype, list(c.shape)] for c in self.spec.replay}
            for name, value in (("capacity", self.capacity), ("columns", ours)):
                if header[name] != value:
                    raise ConfigError(
                        f"{path} holds a replay buffer with {name} {header[name]}, this one has {value}; "
                        "keep the buffer and policy settings or start a fresh buffer"
                    )
            size = header["size"]
            arrays = {name: data[name] for name in self.storage if name in data.files}
        for name, storage in self.storage.items():
            array = arrays.get(name)
            if array is None or array.shape != (size, *storage.shape[1:]) or array.dtype != storage.dtype:
                got = "missing" if array is None else f"{array.dtype}{list(array.shape)}"
                raise ConfigError(f"{path}: {name} is {got}, need {storage.dtype}{[size, *storage.shape[1:]]}")
        for name, array in arrays.items():
            self.storage[name][:size] = array
        self.pos, self.size, self.total_added = header["pos"], size, header["total_added"]
        self.rng.bit_generator.state = header["rng"]


def device_rows(
    replay: ReplayBuffer, device: str, n: int, columns: Iterable[str], latency_dtype: type = np.float64
) -> dict[str, np.ndarray]:
    """The latest ``n`` rows ``device`` sent that the replay still holds, oldest first: the
    ``columns`` asked for, and ``latency_ms``, the decision latency charged to each (the sum of
    the latency components, in ``latency_dtype``). What every per-device latency fit reads."""
    rows = np.nonzero(replay["device_id"] == device_index(device))[0][-n:]
    out = {name: replay[name][rows] for name in columns}
    out["latency_ms"] = np.asarray(sum(np.asarray(replay[c][rows], dtype=latency_dtype) for c in LATENCY_COLUMNS))
    return out
