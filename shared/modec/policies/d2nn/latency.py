"""What D2NN knows of a device's latency: a per-layer table fitted from that device's own samples.

A decision's latency is modelled as ``fixed + sum_l per_module[l] * n_l`` (n_l: modules run in
layer l; ``fixed`` holds the control nodes and the base network's fixed part), fitted by least
squares with non-negative coefficients on the device's latest ``latency_samples`` rows (decision
latency = the charged components summed). The bound of a mask is that prediction times
``1 + margin``, the margin being the ``latency_quantile`` of the samples' relative residuals,
so about that share of decisions stay within their bound. The policy never reads the profile.

Until a device is fitted (its sampling phase) its actor draws masks of every utilisation, so
the samples cover all of them. The table lives in the acting network as buffers (it travels
with the weights); the learner refits a device after every ``latency_refit_every`` new rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from modec.emulation.devices import PROFILES, device_index
from modec.learning.replay import device_rows
from modec.policies.choices import TableFitter

SLACK_RANGE = (-1.0, 1.5)  # a node's slack input, in shares of every optional module's latency


@dataclass(frozen=True)
class LayerBudget:
    """One device's fitted table, read once per decision: how many modules of a layer fit."""

    fixed_ms: float
    per_module_ms: tuple[float, ...]
    margin: float
    modules: int

    @property
    def optional_ms(self) -> float:
        """Predicted latency of every module beyond one per layer."""
        return max(1e-6, sum(self.per_module_ms) * (self.modules - 1))

    def node(self, constraint_ms: float, layer: int, counts_before: list[int]) -> tuple[float, int]:
        """Node ``layer``'s slack (ms left for its layer's optional modules and the later layers',
        as a share of :attr:`optional_ms`) and the most modules of its layer that fit, given the
        modules chosen before it and one module in every later layer (at least one when none fits)."""
        allowed_ms = constraint_ms / (1.0 + self.margin)
        spent = self.fixed_ms + sum(c * n for c, n in zip(self.per_module_ms, counts_before, strict=False))
        spent += sum(self.per_module_ms[layer:])  # one module here and in every later layer
        slack_ms = allowed_ms - spent
        cost = self.per_module_ms[layer]
        extra = self.modules - 1 if cost <= 0 else math.floor(max(slack_ms, 0.0) / cost)
        share = min(max(slack_ms / self.optional_ms, SLACK_RANGE[0]), SLACK_RANGE[1])
        return share, 1 + min(self.modules - 1, extra)


class LayerLatency(nn.Module):
    """Per device (``modec.emulation.devices.PROFILES`` order): fixed ms, ms per module of each layer, margin."""

    coef_ms: torch.Tensor  # buffers (register_buffer), declared for the type checker
    margin: torch.Tensor
    fitted: torch.Tensor

    def __init__(self, layers: int, modules: int) -> None:
        super().__init__()
        self.layers, self.n_modules = layers, modules  # not self.modules: nn.Module.modules() is a method
        self.register_buffer("coef_ms", torch.zeros(len(PROFILES), layers + 1))  # fixed, then per layer
        self.register_buffer("margin", torch.zeros(len(PROFILES)))
        self.register_buffer("fitted", torch.zeros(len(PROFILES), dtype=torch.bool))

    def is_fitted(self, device: str) -> bool:
        return bool(self.fitted[device_index(device)])

    def budget(self, device: str) -> LayerBudget | None:
        """The device's table, or None while it samples."""
        row = device_index(device)
        if not bool(self.fitted[row]):
            return None
        coef = self.coef_ms[row].tolist()
        return LayerBudget(coef[0], tuple(coef[1:]), float(self.margin[row]), self.n_modules)

    def bound_ms(self, device: str, counts: torch.Tensor) -> torch.Tensor:
        """The latency a mask with ``counts`` (..., L) modules per layer is expected to stay within."""
        row = device_index(device)
        coef = self.coef_ms[row]
        return (coef[0] + counts.float() @ coef[1:]) * (1 + self.margin[row])

    @torch.no_grad()
    def fit(self, device: str, counts: np.ndarray, latency_ms: np.ndarray, quantile: float) -> dict[str, float]:
        """Set ``device``'s row from (modules per layer (N, L), decision latency (N,)) samples."""
        row = device_index(device)
        x = np.concatenate([np.ones((len(counts), 1)), np.asarray(counts, dtype=np.float64)], 1)
        y = np.asarray(latency_ms, dtype=np.float64)
        coef = nonnegative_lstsq(x, y)
        predicted = np.maximum(x @ coef, 1e-6)
        margin = max(0.0, float(np.quantile(y / predicted - 1.0, quantile)))
        self.coef_ms[row] = torch.as_tensor(coef, dtype=torch.float32)
        self.margin[row] = margin
        self.fitted[row] = True
        full = (coef[0] + self.n_modules * coef[1:].sum()) * (1 + margin)
        return {
            "fixed_ms": float(coef[0]),
            "full_bound_ms": float(full),
            "margin": margin,
            "abs_error_ms": float(np.abs(predicted - y).mean()),
        }


def nonnegative_lstsq(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares with every coefficient >= 0: a coefficient that comes out negative is fixed
    at zero and the others refitted, until none is (enough for the few columns here)."""
    free = np.ones(x.shape[1], dtype=bool)
    coef = np.zeros(x.shape[1])
    for _ in range(x.shape[1]):
        solution = np.linalg.lstsq(x[:, free], y, rcond=None)[0]
        coef[:] = 0.0
        coef[free] = solution
        if (solution >= 0).all():
            break
        free[np.flatnonzero(free)[solution < 0]] = False
    return np.maximum(coef, 0.0)


def layer_samples(replay, device: str, samples: int, layers: int) -> tuple[np.ndarray, np.ndarray]:
    """The latest ``samples`` rows of ``device``: (modules run per layer (N, L), decision latency (N,))."""
    rows = device_rows(replay, device, samples, ["module_mask"])
    masks = rows["module_mask"]
    return masks.reshape(len(masks), layers, -1).sum(-1), rows["latency_ms"]


class LatencyFitter(TableFitter):
    """The learner's side of a :class:`LayerLatency` (refit bookkeeping: :class:`DeviceFitter`)."""

    table: LayerLatency

    def rows_of(self, replay, device: str) -> tuple[np.ndarray, np.ndarray] | None:
        counts, latency = layer_samples(replay, device, self.samples, self.table.layers)
        return (counts, latency) if len(latency) >= self.table.layers + 1 else None


__all__ = ["LatencyFitter", "LayerBudget", "LayerLatency", "layer_samples", "nonnegative_lstsq"]
