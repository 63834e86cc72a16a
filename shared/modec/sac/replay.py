"""A uniform replay buffer: numpy ring storage, seeded sampling, atomic save and load."""

from __future__ import annotations

import json
import os

import numpy as np
import torch

from modec.errors import ConfigError
from modec.files import atomic_write

FORMAT_VERSION = 1
FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """The last ``capacity`` transitions, oldest overwritten first, sampled uniformly.

    Only ``terminated`` is stored: a truncated episode (time limit) still bootstraps from
    ``next_obs``, so truncation must not reach the buffer as a terminal.
    """

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, seed: int) -> None:
        if capacity < 1:
            raise ConfigError(f"replay capacity {capacity} must be >= 1")
        self.capacity, self.obs_dim, self.action_dim = capacity, obs_dim, action_dim
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.action = np.zeros((capacity, action_dim), dtype=np.float32)
        self.reward = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=bool)
        self.rng = np.random.default_rng(seed)
        self.pos = 0  # row the next transition goes to
        self.size = 0  # filled rows
        self.total_added = 0  # transitions ever added, overwritten ones included

    def __len__(self) -> int:
        return self.size

    def add_batch(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append n consecutive transitions (row i of every array is one); n may exceed capacity."""
        n = len(obs)
        expected = {
            "obs": (obs, (n, self.obs_dim)),
            "action": (action, (n, self.action_dim)),
            "reward": (reward, (n,)),
            "next_obs": (next_obs, (n, self.obs_dim)),
            "terminated": (terminated, (n,)),
        }
        for name, (array, shape) in expected.items():
            if np.shape(array) != shape:
                raise ValueError(f"add_batch: {name} has shape {np.shape(array)}, need {shape}")
        if n == 0:
            return
        # Of a batch larger than the buffer only the last `capacity` rows would survive anyway.
        keep = min(n, self.capacity)
        rows = (self.pos + n - keep + np.arange(keep)) % self.capacity
        self.obs[rows] = obs[n - keep :]
        self.action[rows] = action[n - keep :]
        self.reward[rows] = reward[n - keep :]
        self.next_obs[rows] = next_obs[n - keep :]
        self.terminated[rows] = terminated[n - keep :]
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)
        self.total_added += n

    def sample(self, n: int) -> dict[str, torch.Tensor]:
        """n transitions drawn uniformly with replacement from the filled rows, as tensors.

        Keys: obs, action, reward (float32), next_obs, terminated (bool).
        """
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        rows = self.rng.integers(0, self.size, size=n)
        # Fancy indexing copies, so the tensors never alias the ring storage.
        return {
            "obs": torch.from_numpy(self.obs[rows]),
            "action": torch.from_numpy(self.action[rows]),
            "reward": torch.from_numpy(self.reward[rows]),
            "next_obs": torch.from_numpy(self.next_obs[rows]),
            "terminated": torch.from_numpy(self.terminated[rows]),
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the filled rows, write position and sampler state to one .npz file, atomically."""
        header = {
            "format": FORMAT_VERSION,
            "capacity": self.capacity,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "pos": self.pos,
            "size": self.size,
            "total_added": self.total_added,
            "rng": self.rng.bit_generator.state,
        }
        arrays = {name: getattr(self, name)[: self.size] for name in FIELDS}
        header_array = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        atomic_write(path, lambda file: np.savez(file, header=header_array, **arrays))

    def load(self, path: str | os.PathLike[str]) -> None:
        """Replace this buffer's contents with a file written by ``save``.

        Raises ConfigError if the file was written by a buffer of another capacity or shape.
        """
        with np.load(path, allow_pickle=False) as data:
            missing = [name for name in ("header", *FIELDS) if name not in data.files]
            if missing:
                raise ConfigError(f"{path} is not a replay buffer file: it lacks {missing}")
            header = json.loads(data["header"].tobytes())
            if header.get("format") != FORMAT_VERSION:
                raise ConfigError(f"{path}: replay format {header.get('format')}, need {FORMAT_VERSION}")
            for name in ("capacity", "obs_dim", "action_dim"):
                if header[name] != getattr(self, name):
                    raise ConfigError(
                        f"{path} holds a replay buffer with {name} {header[name]}, this one has "
                        f"{getattr(self, name)}; keep the buffer settings or start a fresh buffer"
                    )
            size = header["size"]
            arrays = {name: data[name] for name in FIELDS}
        for name, array in arrays.items():
            storage = getattr(self, name)
            if array.shape != (size, *storage.shape[1:]) or array.dtype != storage.dtype:
                raise ConfigError(
                    f"{path}: {name} is {array.dtype}{list(array.shape)}, "
                    f"need {storage.dtype}{[size, *storage.shape[1:]]}"
                )
        for name, array in arrays.items():
            getattr(self, name)[:size] = array
        self.pos, self.size, self.total_added = header["pos"], size, header["total_added"]
        self.rng.bit_generator.state = header["rng"]
