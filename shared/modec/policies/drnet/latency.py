"""What each device's decisions cost, as DRNet's routers know it: learned from that device's samples.

A DRNet decision's latency is, on every device, close to linear in the conv branches it runs per
cell (every other unit runs every step, and each conv branch of a cell is the same unit), so per
device the table holds

    latency_ms ~ fixed_ms + sum over cells c of branch_ms[c] * conv branches run in c

fitted by least squares on the device's own latest ``latency_samples`` rows, and a safety margin:
the ``latency_quantile`` of the samples' relative residuals, so that ``(fixed + sum) * (1 + margin)``
bounds that share of them. The table is a set of buffers of the acting network (it travels with the
weights); the policy never reads a device profile. Until a device has ``latency_samples`` rows (its
sampling phase) its actor draws gates of every usage, so the fit sees them all; the learner refits
after every ``latency_refit_every`` new rows, the earlier fit as a weak prior (ridge towards it), so
that a refit on rows whose usage no longer varies keeps what the sampling phase taught.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from modec.emulation.devices import PROFILES, device_index
from modec.learning.replay import device_rows
from modec.policies.choices import TableFitter

RIDGE = 1e-3  # pull towards the earlier fit, per sample: enough to fix what the rows leave free


class BranchLatency(nn.Module):
    """Per device (``modec.emulation.devices.PROFILES`` order): fixed ms, ms per conv branch of each cell,
    margin, and whether it is fitted (buffers, so they are published with the weights)."""

    coef: Tensor  # buffers (register_buffer), declared for the type checker
    margin: Tensor
    fitted: Tensor

    def __init__(self, cells: int) -> None:
        super().__init__()
        self.cells = cells
        self.register_buffer("coef", torch.zeros(len(PROFILES), cells + 1))
        self.register_buffer("margin", torch.zeros(len(PROFILES)))
        self.register_buffer("fitted", torch.zeros(len(PROFILES), dtype=torch.bool))

    def is_fitted(self, device: str) -> bool:
        return bool(self.fitted[device_index(device)])

    def remaining(self, constraint_ms: Tensor, device: Tensor) -> tuple[Tensor, Tensor]:
        """For each row (constraint (B,), device index (B,)): the ms its conv branches may take within
        the bound, and each cell's ms per conv branch (B, cells). inf where the device is not fitted
        or there is no deadline (then nothing limits the branches)."""
        coef = self.coef[device]
        known = self.fitted[device] & torch.isfinite(constraint_ms)
        left = constraint_ms / (1 + self.margin[device]) - coef[:, 0]
        return torch.where(known, left, torch.inf), coef[:, 1:]

    def bound_ms(self, counts: Tensor, device: Tensor) -> Tensor:
        """The latency the table expects decisions with ``counts`` (B, cells) conv branches to stay within."""
        coef = self.coef[device]
        return (coef[:, 0] + (counts * coef[:, 1:]).sum(-1)) * (1 + self.margin[device])

    @torch.no_grad()
    def fit(self, device: str, counts: np.ndarray, latency_ms: np.ndarray, quantile: float) -> dict[str, float]:
        """Set ``device``'s row from samples: (n, cells) conv branches run, (n,) decision latency."""
        row = device_index(device)
        x = np.concatenate([np.ones((len(counts), 1)), np.asarray(counts, dtype=np.float64)], axis=1)
        y = np.asarray(latency_ms, dtype=np.float64)
        prior = self.coef[row].double().numpy() if bool(self.fitted[row]) else np.zeros(self.cells + 1)
        ridge = RIDGE * len(y) * np.eye(self.cells + 1)
        coef = np.linalg.solve(x.T @ x + ridge, x.T @ y + ridge @ prior)
        coef[1:] = np.maximum(coef[1:], 0.0)  # a conv branch never saves time
        coef[0] = float(np.mean(y - x[:, 1:] @ coef[1:]))  # the intercept for those slopes
        predicted = np.maximum(x @ coef, 1e-6)
        margin = max(0.0, float(np.quantile(y / predicted - 1, quantile)))
        self.coef[row] = torch.as_tensor(coef, dtype=torch.float32)
        self.margin[row] = margin
        self.fitted[row] = True
        figures = {"abs_error_ms": float(np.mean(np.abs(predicted - y))), "margin": margin, "fixed_ms": float(coef[0])}
        figures.update({f"cell{c + 1}_branch_ms": float(coef[c + 1]) for c in range(self.cells)})
        return figures


def branch_samples(replay: Any, device: str, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """The latest ``samples`` rows of ``device``: (n, cells) conv branches run, (n,) decision latency."""
    rows = device_rows(replay, device, samples, ["branch_mask"])
    counts = np.asarray(rows["branch_mask"]).sum(-1)
    return counts, rows["latency_ms"].reshape(len(counts))


class BranchLatencyFitter(TableFitter):
    """The learner's side of a :class:`BranchLatency` (refit bookkeeping: :class:`DeviceFitter`)."""

    table: BranchLatency

    def rows_of(self, replay: Any, device: str) -> tuple[np.ndarray, np.ndarray] | None:
        counts, latency = branch_samples(replay, device, self.samples)
        return (counts, latency) if len(latency) >= self.table.cells + 1 else None

    def figures(self, device: str, fit: dict[str, float]) -> dict[str, float]:
        return {f"{device}_abs_error_ms": fit["abs_error_ms"], f"{device}_margin": fit["margin"]}


LATENCY_FIGURES: dict[str, tuple[str, str]] = {
    **{f"{device}_abs_error_ms": ("latency table error, predicted vs charged", "ms") for device in PROFILES},
    **{f"{device}_margin": ("latency table safety margin", "fraction of prediction") for device in PROFILES},
}
__all__ = ["LATENCY_FIGURES", "BranchLatency", "BranchLatencyFitter", "branch_samples"]
