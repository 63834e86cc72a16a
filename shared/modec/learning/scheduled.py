"""The skeleton every policy's learner shares: named schedules, one update function each, the
count of updates each has done (across resumes), and the hooks the learner service calls.

A policy's learner subclasses :class:`ScheduledLearner`, gives its acting network and its
``(schedule, update)`` pairs, its :attr:`fitter` if it fits per-device latency models (then
:meth:`maintain`, :meth:`sampling` and :meth:`fitting` run and report it), and overrides only
what is its own: its part of :meth:`state_dict` / :meth:`load_state_dict`
and :meth:`describe`. The service owns the rest (when to publish, when to checkpoint).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from modec.learning.schedule import Schedule

UpdateFn = Callable[[dict[str, Tensor]], dict[str, float]]
"""One gradient update of a schedule's networks on a minibatch; its figures for telemetry."""

IDLE = Schedule("idle", 1e-9, 1, 0, (), ())
"""A schedule that never falls due: what a learner that trains nothing runs (flow control stays sane)."""


N = TypeVar("N", bound=nn.Module)


class ScheduledLearner(Generic[N]):
    """Schedules, their update functions and counts; the hooks of :class:`~modec.policies.base.PolicyLearner`.

    Generic over the acting network's type (``ScheduledLearner[ModecNetwork]``), so a subclass's
    ``self.network`` is its own network."""

    sampling_label = "latency sampling"  # how the progress line names the devices still sampling
    fitter: Any = None  # a modec.policies.choices.DeviceFitter: the per-device fits maintain() runs

    def __init__(self, network: N, schedules: Sequence[tuple[Schedule, UpdateFn]]) -> None:
        self.network: N = network  # the acting network: what the service publishes
        pairs = list(schedules) or [(IDLE, _never)]
        names = [s.name for s, _ in pairs]
        if len(set(names)) != len(names):
            raise ValueError(f"schedule names must differ, got {names}")
        self.schedules: tuple[Schedule, ...] = tuple(s for s, _ in pairs)
        self._update_fns: dict[str, UpdateFn] = {s.name: fn for s, fn in pairs}
        self.counts: dict[str, int] = dict.fromkeys(names, 0)
        self.obs_norm: Any = None  # an ObsNormalizer on the acting network, with its running moments
        self.moments: Any = None

    def normalise_observations(self, state_dim: int) -> None:
        """From now on learn on observations whose first ``state_dim`` entries are normalised by the
        running statistics of every row observed (:mod:`modec.learning.normalizer`); the
        normaliser joins the acting network as ``obs_norm``, so it is published with it."""
        from modec.learning.normalizer import ObsNormalizer, RunningMoments

        self.obs_norm, self.moments = ObsNormalizer(state_dim), RunningMoments(state_dim)
        self.network.add_module("obs_norm", self.obs_norm)

    def observe(self, rows: Mapping[str, Any]) -> None:
        """Rows that arrived (before they are sampled): the running statistics take them in."""
        if self.moments is None:
            return
        self.moments.update(np.asarray(rows["obs"])[:, : self.obs_norm.state_dim])
        self.obs_norm.mean.copy_(torch.from_numpy(self.moments.mean))
        self.obs_norm.std.copy_(torch.from_numpy(self.moments.std))

    @property
    def updates(self) -> int:
        """Updates done over all schedules, across resumes."""
        return sum(self.counts.values())

    def done(self, schedule: str) -> int:
        """Updates done by one schedule, across resumes."""
        return self.counts.get(schedule, 0)

    def update(self, schedule: Schedule, minibatch: dict[str, Tensor]) -> dict[str, float]:
        """One update of ``schedule``'s networks; returns its figures for telemetry."""
        fn = self._update_fns.get(schedule.name)
        if fn is None:
            raise ValueError(f"{type(self).__name__} has no schedule {schedule.name!r}; it has {list(self.counts)}")
        if self.obs_norm is not None:
            with torch.no_grad():
                minibatch = {
                    **minibatch,
                    **{k: self.obs_norm(minibatch[k]) for k in ("obs", "next_obs") if k in minibatch},
                }
        figures = fn(minibatch)
        self.counts[schedule.name] += 1
        return figures

    # ---------------------------------------------------------------- hooks with defaults
    def maintain(
        self, replay: Any, received_by_device: Mapping[str, int], background: bool = False
    ) -> dict[str, float]:
        """Upkeep between updates: the fits of the :attr:`fitter` that are due; the figures of what
        changed the acting network (then the service publishes it). ``received_by_device``: rows
        received per device, all sessions. ``background``: a slow fit runs on a thread of its own
        and a later call applies it (the learner service's loop never waits for one)."""
        return {} if self.fitter is None else self.fitter.maintain(replay, received_by_device, background)

    def finish_fit(self, limit_s: float | None = None) -> dict[str, float]:
        """The fit under way run to its end (for at most ``limit_s``) and applied: the learner's
        stop, before its last checkpoint; the figures of what changed the acting network."""
        return {} if self.fitter is None else self.fitter.finish(limit_s)

    def sampling(self) -> list[str]:
        """Devices still sampling their latencies, e.g. ``["orin 420/1000"]``, and the fit running."""
        return [] if self.fitter is None else self.fitter.sampling()

    def fitting(self) -> dict[str, Any] | None:
        """The fit running beside the loop (device, share done, seconds), or None."""
        return None if self.fitter is None else self.fitter.fitting()

    def phase(self, received: int) -> str:
        """What is being learned now, for the progress line: devices sampling, then the schedules
        whose phase holds ``received`` env steps."""
        parts = [f"{self.sampling_label} {', '.join(sampling)}"] if (sampling := self.sampling()) else []
        for s in self.schedules:
            if s is not IDLE and received >= s.start_step and (s.stop_step is None or received < s.stop_step):
                parts.append(s.name)
        return " + ".join(parts) or "waiting"

    def state_dict(self) -> dict[str, Any]:
        """The counts (and the running moments); a subclass adds its networks, optimisers and the rest."""
        state: dict[str, Any] = {"counts": dict(self.counts)}
        if self.moments is not None:
            state["moments"] = self.moments.state_dict()
            # a copy: where the acting network is saved whole its buffers are in its state too
            state["obs_norm"] = {k: v.clone() for k, v in self.obs_norm.state_dict().items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.counts.update({k: int(v) for k, v in state["counts"].items() if k in self.counts})
        if self.moments is not None:
            self.moments.load_state_dict(state["moments"])
            self.obs_norm.load_state_dict(state["obs_norm"])

    def describe(self) -> dict[str, Any]:
        """The effective hyper-parameters (JSON-able), for ``summary.json``; a subclass adds its own."""
        return {"schedules": {s.name: s.describe() for s in self.schedules}}


def _never(minibatch: dict[str, Tensor]) -> dict[str, float]:
    raise ValueError("the idle schedule never falls due")


__all__ = ["IDLE", "ScheduledLearner", "UpdateFn"]
