"""The skeleton every policy's learner shares: named schedules, one update function each, the
count of updates each has done (across resumes), and the hooks the learner service calls.

A policy's learner subclasses :class:`ScheduledLearner`, gives its acting network and its
``(schedule, update)`` pairs, and overrides only what is its own: :meth:`maintain` (upkeep
between updates, e.g. fitting each device's latency table), :meth:`sampling` (devices still in a
sampling phase, for the progress line), its part of :meth:`state_dict` / :meth:`load_state_dict`
and :meth:`describe`. The service owns the rest (when to publish, when to checkpoint).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Generic, TypeVar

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

    def __init__(self, network: N, schedules: Sequence[tuple[Schedule, UpdateFn]]) -> None:
        self.network: N = network  # the acting network: what the service publishes
        pairs = list(schedules) or [(IDLE, _never)]
        names = [s.name for s, _ in pairs]
        if len(set(names)) != len(names):
            raise ValueError(f"schedule names must differ, got {names}")
        self.schedules: tuple[Schedule, ...] = tuple(s for s, _ in pairs)
        self._update_fns: dict[str, UpdateFn] = {s.name: fn for s, fn in pairs}
        self.counts: dict[str, int] = dict.fromkeys(names, 0)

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
        figures = fn(minibatch)
        self.counts[schedule.name] += 1
        return figures

    # ---------------------------------------------------------------- hooks with defaults
    def maintain(self, replay: Any, received_by_device: Mapping[str, int]) -> dict[str, float]:
        """Upkeep between updates; the figures of what changed the acting network (then the
        service publishes it). ``received_by_device``: rows received per device, all sessions."""
        return {}

    def sampling(self) -> list[str]:
        """Devices still sampling their latencies, e.g. ``["orin 420/1000"]`` (none by default)."""
        return []

    def phase(self, received: int) -> str:
        """What is being learned now, for the progress line: devices sampling, then the schedules
        whose phase holds ``received`` env steps."""
        parts = [f"{self.sampling_label} {', '.join(sampling)}"] if (sampling := self.sampling()) else []
        for s in self.schedules:
            if s is not IDLE and received >= s.start_step and (s.stop_step is None or received < s.stop_step):
                parts.append(s.name)
        return " + ".join(parts) or "waiting"

    def state_dict(self) -> dict[str, Any]:
        """The counts; a subclass adds its networks, optimisers and the rest."""
        return {"counts": dict(self.counts)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.counts.update({k: int(v) for k, v in state["counts"].items() if k in self.counts})

    def describe(self) -> dict[str, Any]:
        """The effective hyper-parameters (JSON-able), for ``summary.json``; a subclass adds its own."""
        return {"schedules": {s.name: s.describe() for s in self.schedules}}


def _never(minibatch: dict[str, Tensor]) -> dict[str, float]:
    raise ValueError("the idle schedule never falls due")


__all__ = ["IDLE", "ScheduledLearner", "UpdateFn"]
