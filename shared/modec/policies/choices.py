"""What each of a policy's discrete execution options costs on each device, learned from samples.

Baselines that execute one of a few fixed options per step (DS-Net's width ratios, RL-AA's
low-level policies) follow the constraint through a :class:`ChoiceLatency` table: per device and
option, a bound on the decision latency (the ``quantile`` of that device's own samples of that
option). The policy never reads the device profile: until a device has ``samples`` rows (its
sampling phase) its actor draws options uniformly, so every option is sampled; the learner then
fits the device's row of the table from those rows (:func:`fit_from_replay`), publishes it with the
weights, and refits it every ``refit_every`` new rows. Acting, the largest option whose bound fits
the step's constraint runs (options are ordered cheapest first); the cheapest when none fits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from modec.emulation.devices import PROFILES, device_index
from modec.learning.replay import device_rows


class ChoiceLatency(nn.Module):
    """Per device (``modec.emulation.devices.PROFILES`` order) and option: the latency bound in ms (a buffer,
    so it travels with the weights), inf while the device's row is not fitted."""

    bound_ms: Tensor  # buffers (register_buffer), declared for the type checker
    fitted: Tensor

    def __init__(self, n_options: int) -> None:
        super().__init__()
        if n_options < 1:
            raise ValueError("a choice needs at least one option")
        self.n_options = n_options
        self.register_buffer("bound_ms", torch.full((len(PROFILES), n_options), math.inf))
        self.register_buffer("fitted", torch.zeros(len(PROFILES), dtype=torch.bool))

    def is_fitted(self, device: str) -> bool:
        return bool(self.fitted[device_index(device)])

    def choose(self, device: str, constraint_ms: float, rng: np.random.Generator) -> int:
        """The option to run: uniform while ``device`` samples, else the largest that fits (inf: the largest)."""
        if math.isinf(constraint_ms):
            return self.n_options - 1
        row = device_index(device)
        if not bool(self.fitted[row]):
            return int(rng.integers(0, self.n_options))
        fits = (self.bound_ms[row] <= constraint_ms).nonzero()
        return int(fits.max()) if len(fits) else 0

    @torch.no_grad()
    def fit(self, device: str, options: np.ndarray, latency_ms: np.ndarray, quantile: float) -> dict[str, float]:
        """Set ``device``'s row from (option, decision latency) samples. An option without samples
        keeps the bound an earlier fit gave it (once fitted, the dear options are rarely run, so a
        refit's latest rows seldom hold them), else gets the bound of the next dearer option that
        has one (or inf: never chosen as fitting)."""
        row = device_index(device)
        options, latency_ms = np.asarray(options, dtype=np.int64), np.asarray(latency_ms, dtype=np.float64)
        earlier = self.bound_ms[row].double().numpy() if bool(self.fitted[row]) else None
        bounds = np.full(self.n_options, math.inf)
        for option in range(self.n_options):
            own = latency_ms[options == option]
            if len(own):
                bounds[option] = float(np.quantile(own, quantile))
            elif earlier is not None:
                bounds[option] = float(earlier[option])
        for option in range(self.n_options - 2, -1, -1):  # unsampled: as dear as the next one up
            if math.isinf(bounds[option]):
                bounds[option] = bounds[option + 1]
        # options run more of the network the dearer they are: a dearer option's bound below a
        # cheaper one's is its samples' noise (a contention spike in the cheaper one's), not a saving
        bounds = np.maximum.accumulate(bounds)
        self.bound_ms[row] = torch.as_tensor(bounds, dtype=torch.float32)
        self.fitted[row] = True
        return {f"option{i}_bound_ms": float(b) for i, b in enumerate(bounds)}


def device_samples(replay, device: str, column: str, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """The latest ``samples`` rows of ``device`` in ``replay``: (option column, decision latency ms)."""
    rows = device_rows(replay, device, samples, [column])
    return np.asarray(rows[column]).astype(np.int64).reshape(len(rows["latency_ms"])), rows["latency_ms"]


class DeviceFitter:
    """The learner's side of a per-device latency table: which device is due a (re)fit, and the log.

    A device is due once it has sent ``samples`` rows, then after every ``refit_every`` new ones.
    Subclasses give :meth:`fit_device` (fit one device from the replay; None when its rows have
    left it) and :meth:`figures` (what a fit reports). Call :meth:`maintain` from the policy
    learner's ``maintain(replay, received_by_device)``.
    """

    def __init__(self, samples: int, quantile: float, refit_every: int) -> None:
        self.samples, self.quantile, self.refit_every = samples, quantile, refit_every
        self.log: dict[str, dict[str, float]] = {}  # device -> its last fit
        self.rows_seen: dict[str, int] = dict.fromkeys(PROFILES, 0)

    def fit_device(self, replay, device: str) -> tuple[int, dict[str, float]] | None:
        """Fit ``device`` from its latest rows: (samples used, the fit's figures), or None."""
        raise NotImplementedError

    def figures(self, device: str, fit: dict[str, float]) -> dict[str, float]:
        """The telemetry figures of one fit (default: every figure, prefixed by the device)."""
        return {f"{device}_{k}": v for k, v in fit.items()}

    def maintain(self, replay, received_by_device: Mapping[str, int]) -> dict[str, float]:
        """Fit each device that is due; the figures of the fits done (empty: nothing changed)."""
        figures: dict[str, float] = {}
        if len(replay) == 0:
            return figures
        for device in PROFILES:
            total = self.rows_seen[device] = int(received_by_device.get(device, 0))
            last = self.log.get(device)
            if last is None:
                due = total >= self.samples
            else:
                due = bool(self.refit_every) and total - last["rows"] >= self.refit_every
            if not due:
                continue
            done = self.fit_device(replay, device)
            if done is None:
                continue  # its rows have left the replay: keep the table it has
            n, fit = done
            self.log[device] = {"rows": total, "samples": n, "fits": last["fits"] + 1 if last else 1}
            self.log[device].update({k: round(v, 4) for k, v in fit.items()})
            figures.update(self.figures(device, fit))
        return figures

    def sampling(self) -> list[str]:
        """Devices still in their sampling phase (seen, not fitted), for the progress line."""
        return [f"{d} {n}/{self.samples}" for d, n in self.rows_seen.items() if n > 0 and d not in self.log]

    def state_dict(self) -> dict:
        return {"log": {d: dict(v) for d, v in self.log.items()}, "rows_seen": dict(self.rows_seen)}

    def load_state_dict(self, state: dict) -> None:
        self.log = {d: dict(v) for d, v in state["log"].items()}
        self.rows_seen.update({k: int(v) for k, v in state["rows_seen"].items()})


class ChoiceFitter(DeviceFitter):
    """Fits a :class:`ChoiceLatency` from the option column ``column`` and the rows' latency."""

    def __init__(self, table: ChoiceLatency, column: str, samples: int, quantile: float, refit_every: int) -> None:
        super().__init__(samples, quantile, refit_every)
        self.table, self.column = table, column

    def fit_device(self, replay, device: str) -> tuple[int, dict[str, float]] | None:
        options, latency = device_samples(replay, device, self.column, self.samples)
        if len(options) == 0:
            return None
        return len(options), self.table.fit(device, options, latency, self.quantile)

    def figures(self, device: str, fit: dict[str, float]) -> dict[str, float]:
        return {f"{device}_largest_bound_ms": fit[f"option{self.table.n_options - 1}_bound_ms"]}


__all__ = ["ChoiceFitter", "ChoiceLatency", "DeviceFitter", "device_samples"]
