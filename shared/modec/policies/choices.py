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

import copy
import math
import time
from collections.abc import Generator, Mapping
from typing import Any, cast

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


FitSteps = Generator[float, None, "tuple[int, dict[str, float]]"]
"""A fit in slices: it yields the share done after each slice of its work and returns (samples
used, the fit's figures)."""


class FitJob:
    """One device's fit under way: the rows it reads (copied out of the replay), the copy of the
    module it changes, and its steps. The live module is untouched until the fit is applied."""

    def __init__(self, device: str, rows: int, samples: Any, model: nn.Module, steps: FitSteps) -> None:
        self.device, self.rows, self.samples, self.model, self.steps = device, rows, samples, model, steps
        self.progress = 0.0  # share of the fit done, for the progress line
        self.started = time.monotonic()
        self.busy_s = 0.0  # time spent in its slices
        self.result: tuple[int, dict[str, float]] | None = None

    def advance(self, budget_s: float | None) -> bool:
        """Run slices until ``budget_s`` is spent (None: to the end); True once it is done."""
        started = time.monotonic()
        try:
            while budget_s is None or time.monotonic() - started < budget_s:
                self.progress = next(self.steps)
        except StopIteration as done:
            self.result = done.value
        finally:
            self.busy_s += time.monotonic() - started
        return self.result is not None


class DeviceFitter:
    """The learner's side of a per-device latency model: which device is due a (re)fit, the fit,
    and the log.

    A device is due once it has sent ``samples`` rows, then after every ``refit_every`` new ones.
    A fit has three parts, so that a slow one never holds the learner's loop (issue 24):
    :meth:`rows_of` copies the device's latest ``samples`` rows out of the replay, :meth:`fit`
    fits a copy of :meth:`target` on them in slices (a generator that yields after each slice),
    and once it is done the copy's state is loaded into the live module (then published).
    Subclasses give those three and :meth:`figures` (what a fit reports). :meth:`maintain` runs
    them: to the end (``background`` false: the result is there when it returns), or for at most
    ``slice_s`` a call, one fit at a time, applied by the call that finishes it (and reported then).
    Slices, not a thread: the fit's many small tensor operations and the learner's updates would
    fight for the GIL (a thread ran the adapter fit at a tenth of its speed here, and slowed the
    updates by a quarter).
    """

    slice_s = 0.05  # the most a background call spends on a fit

    def __init__(self, samples: int, quantile: float, refit_every: int) -> None:
        self.samples, self.quantile, self.refit_every = samples, quantile, refit_every
        self.log: dict[str, dict[str, float]] = {}  # device -> its last fit
        self.rows_seen: dict[str, int] = dict.fromkeys(PROFILES, 0)
        self.job: FitJob | None = None  # the fit under way (background)

    def target(self, device: str) -> nn.Module:
        """The module a fit of ``device`` changes (a latency table, or the device's adapter)."""
        raise NotImplementedError

    def rows_of(self, replay, device: str) -> Any | None:
        """Copies of ``device``'s latest rows for a fit, or None when the replay holds too few."""
        raise NotImplementedError

    def fit(self, device: str, samples: Any, model: nn.Module) -> FitSteps:
        """Fit ``model`` (a copy of :meth:`target`) on ``samples``, yielding the share done after
        each slice; returns (samples used, the fit's figures)."""
        raise NotImplementedError

    def applied(self, device: str, samples: Any) -> None:
        """Called once a fit of ``device`` is in the live module."""

    def figures(self, device: str, fit: dict[str, float]) -> dict[str, float]:
        """The telemetry figures of one fit (default: every figure, prefixed by the device)."""
        return {f"{device}_{k}": v for k, v in fit.items()}

    def maintain(self, replay, received_by_device: Mapping[str, int], background: bool = False) -> dict[str, float]:
        """Fit each device that is due; the figures of the fits applied by this call (empty:
        nothing changed). ``background``: spend at most :attr:`slice_s` on the fit under way (or
        on a new one) and return; a later call goes on with it (the learner calls it every turn
        of its loop while a fit is under way: most of an idle learner's time, a sixth of a busy one's)."""
        budget = self.slice_s
        figures: dict[str, float] = {}
        for device in PROFILES:
            self.rows_seen[device] = int(received_by_device.get(device, 0))
        if self.job is not None:
            if not self.job.advance(budget):
                return figures
            figures.update(self._apply(self.job))
            self.job = None
            return figures  # this call's time is spent; the next device starts on the next call
        if len(replay) == 0:
            return figures
        for device in PROFILES:
            total, last = self.rows_seen[device], self.log.get(device)
            if last is None:
                due = total >= self.samples
            else:
                due = bool(self.refit_every) and total - last["rows"] >= self.refit_every
            if not due:
                continue
            samples = self.rows_of(replay, device)
            if samples is None:
                continue  # its rows have left the replay: keep what it has
            model = copy.deepcopy(self.target(device))
            job = FitJob(device, total, samples, model, self.fit(device, samples, model))
            if not background:
                job.advance(None)
                figures.update(self._apply(job))
                continue
            if job.advance(budget):
                figures.update(self._apply(job))  # a quick fit (a latency table): done in one slice
            else:
                self.job = job
            break  # one fit a call
        return figures

    def finish(self, limit_s: float | None = None) -> dict[str, float]:
        """Run the fit under way (background) to its end, for at most ``limit_s`` (None: no
        limit), and apply it; its figures (empty: none was under way, or it did not end within
        the limit and is dropped: a resumed learner finds the device due and fits it again). The
        learner calls it before its last checkpoint: a fit dropped there left the device unfitted
        in the published weights (a run under load stopped with Xavier's adapter fit at 80%, and
        every evaluation on Xavier drew its budgets at random)."""
        job, self.job = self.job, None
        if job is None or not job.advance(limit_s):
            return {}
        return self._apply(job)

    def _apply(self, job: FitJob) -> dict[str, float]:
        assert job.result is not None
        self.target(job.device).load_state_dict(job.model.state_dict())
        self.applied(job.device, job.samples)
        n, fit = job.result
        last = self.log.get(job.device)
        self.log[job.device] = {"rows": job.rows, "samples": n, "fits": last["fits"] + 1 if last else 1}
        self.log[job.device].update({k: round(v, 4) for k, v in fit.items()})
        self.log[job.device]["fit_busy_s"] = round(job.busy_s, 3)  # the fit's own time, in all its slices
        self.log[job.device]["fit_wall_s"] = round(time.monotonic() - job.started, 3)
        return self.figures(job.device, fit)

    def sampling(self) -> list[str]:
        """Devices still in their sampling phase (seen, not fitted), and the fit under way, for the progress line."""
        out = [f"{d} {n}/{self.samples}" for d, n in self.rows_seen.items() if n > 0 and d not in self.log]
        if self.job is not None:
            out.append(f"{self.job.device} fitting {self.job.progress:.0%}")
        return out

    def fitting(self) -> dict[str, Any] | None:
        """The fit under way: its device, share done and seconds since it started (None: none)."""
        job = self.job
        if job is None:
            return None
        since = round(time.monotonic() - job.started, 1)
        return {"device": job.device, "progress": round(job.progress, 3), "seconds": since}

    def state_dict(self) -> dict:
        # a fit under way is not in the log: a resumed learner finds its device due and fits it again
        return {"log": {d: dict(v) for d, v in self.log.items()}, "rows_seen": dict(self.rows_seen)}

    def load_state_dict(self, state: dict) -> None:
        self.log = {d: dict(v) for d, v in state["log"].items()}
        self.rows_seen.update({k: int(v) for k, v in state["rows_seen"].items()})


class TableFitter(DeviceFitter):
    """A fitter of a per-device latency table (``table.fit(device, values, latency_ms, quantile)``
    sets one device's row): one quick fit, in a single slice. Subclasses give :meth:`rows_of`
    (the ``(values, latency_ms)`` a fit reads) and, where they differ, :meth:`figures`."""

    def __init__(self, table: nn.Module, samples: int, quantile: float, refit_every: int) -> None:
        super().__init__(samples, quantile, refit_every)
        self.table = table

    def target(self, device: str) -> nn.Module:
        return self.table

    def fit(self, device: str, samples: Any, model: nn.Module) -> FitSteps:
        values, latency = samples
        return len(latency), cast(Any, model).fit(device, values, latency, self.quantile)
        yield  # a generator of no slice: one quick fit


class ChoiceFitter(TableFitter):
    """Fits a :class:`ChoiceLatency` from the option column ``column`` and the rows' latency."""

    def __init__(self, table: ChoiceLatency, column: str, samples: int, quantile: float, refit_every: int) -> None:
        super().__init__(table, samples, quantile, refit_every)
        self.column, self.n_options = column, table.n_options

    def rows_of(self, replay, device: str) -> tuple[np.ndarray, np.ndarray] | None:
        options, latency = device_samples(replay, device, self.column, self.samples)
        return (options, latency) if len(options) else None

    def figures(self, device: str, fit: dict[str, float]) -> dict[str, float]:
        return {f"{device}_largest_bound_ms": fit[f"option{self.n_options - 1}_bound_ms"]}


__all__ = ["ChoiceFitter", "ChoiceLatency", "DeviceFitter", "FitJob", "FitSteps", "TableFitter", "device_samples"]
