"""Running normalisation of the observations' state part (``--obs-norm``), the same on the device
and on the learner.

The learner accumulates the mean and variance of every row's state (the 39-d state or an
encoder's latent; never the task one-hot, never pixels) as rows arrive, and writes them into an
:class:`ObsNormalizer` registered on the acting network as ``obs_norm``: its two buffers travel
with every published version, so an actor normalises with exactly the statistics the weights
were trained with. Learning reads ``(state - mean) / std``, clipped to +-``CLIP`` (as
Stable-Baselines3's VecNormalize), for obs and next_obs alike; until the first rows arrive the
normaliser is the identity.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

CLIP = 10.0
EPSILON = 1e-8


class ObsNormalizer(nn.Module):
    """``(state - mean) / std`` on the first ``state_dim`` entries of an observation; the rest as it is."""

    mean: Tensor
    std: Tensor

    def __init__(self, state_dim: int) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.register_buffer("mean", torch.zeros(state_dim))
        self.register_buffer("std", torch.ones(state_dim))

    def forward(self, obs: Tensor) -> Tensor:
        state = ((obs[..., : self.state_dim] - self.mean) / self.std).clamp(-CLIP, CLIP)
        return torch.cat([state, obs[..., self.state_dim :]], dim=-1)

    def normalise_one(self, obs: np.ndarray) -> np.ndarray:
        """The same for one float32 observation (the actor's batch-1 path), or for a batch of
        them, (B, obs_dim)."""
        out = obs.copy()
        mean, std = self.mean.numpy(), self.std.numpy()
        d = self.state_dim
        np.clip((obs[..., :d] - mean) / std, -CLIP, CLIP, out=out[..., :d])
        return out


class RunningMoments:
    """Mean and variance over every row seen (Chan et al.'s parallel update), in float64."""

    def __init__(self, dim: int) -> None:
        self.count = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)

    def update(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        n = len(rows)
        if n == 0:
            return
        mean, m2 = rows.mean(0), ((rows - rows.mean(0)) ** 2).sum(0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + m2 + delta**2 * self.count * n / total
        self.count = total

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.m2 / max(self.count, 1) + EPSILON)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "mean": torch.from_numpy(self.mean), "m2": torch.from_numpy(self.m2)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.count = int(state["count"])
        self.mean = np.asarray(state["mean"], dtype=np.float64).copy()
        self.m2 = np.asarray(state["m2"], dtype=np.float64).copy()


__all__ = ["CLIP", "ObsNormalizer", "RunningMoments"]
