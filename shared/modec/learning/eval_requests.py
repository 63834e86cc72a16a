"""Evaluation during training, the learner's side: when to ask, what came back, which was best.

Every ``every`` env steps received the learner snapshots its acting weights and asks the
evaluator to run them (the weights travel with the request, so what is evaluated is exactly
what was snapshotted); a report keeps the curve (each point: success rate with its number of
episodes and 95% Wilson interval, return, misses) and says whether that version is the best so far
(success rate first, mean return to break ties). The best version's snapshot is what the learner
writes to ``learner/best/``.

A request is known by its version and env steps: the same weights asked for again (no update
came between two evaluations) make a second point of the curve, not a refused report. The newest
``KEEP`` requests wait for their reports, however fast versions go by. The evaluator drops a request
that a newer one overtook while it was busy, so only the newest request (``newest``) is sure to be
answered. A run ends once it is (``waiting``), so the last point of the curve is at the run's last
env steps.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from modec.wire.models import EvalReport, EvalRequest

EVAL_FIGURES: dict[str, tuple[str, str]] = {
    "success_rate": ("evaluation success", "fraction of episodes"),
    "mean_return": ("evaluation return", "sum of rewards"),
    "miss_rate": ("evaluation misses", "fraction of steps"),
}
"""What each evaluation during training reports, for the dashboard (schedule ``eval``)."""


KEEP = 8
"""Requests whose reports are still taken (older ones were overtaken at the evaluator)."""


@dataclass
class TrainingEvaluation:
    every: int
    learner_started_at: float
    next_at: int = 0
    curve: list[dict[str, Any]] = field(default_factory=list)
    best: dict[str, Any] | None = None
    pending: dict[tuple[int, int], bytes] = field(default_factory=dict)  # (version, env steps) -> snapshot
    rejected: int = 0
    newest: tuple[int, int] | None = None  # the last request asked; still pending until its report comes
    asked_s: dict[tuple[int, int], float] = field(default_factory=dict)  # request -> learner seconds when asked

    def __post_init__(self) -> None:
        if not self.next_at:
            self.next_at = self.every

    def due(self, received: int) -> bool:
        return self.every > 0 and received >= self.next_at

    def waiting(self, received: int) -> bool:
        """True while an evaluation is due but not asked for, or the newest one asked is not back."""
        return self.due(received) or self.newest in self.pending

    def request(self, version: int, received: int, tensors: bytes) -> EvalRequest:
        """Snapshot ``tensors`` as ``version`` and the request that asks for its evaluation."""
        while self.next_at <= received:
            self.next_at += self.every
        self.newest = (version, received)
        self.pending[self.newest] = tensors
        self.asked_s[self.newest] = max(0.0, time.time() - self.learner_started_at)
        while len(self.pending) > KEEP:  # a few in flight at most (never the newest: it went in last)
            dropped = next(iter(self.pending))
            del self.pending[dropped]
            self.asked_s.pop(dropped, None)
        return EvalRequest(
            learner_started_at=self.learner_started_at, version=version, env_steps=received, tensors=tensors
        )

    def take(self, report: EvalReport) -> bytes | None:
        """Record ``report``; the evaluated snapshot if it is the best so far, else None."""
        asked = (report.version, report.env_steps)
        if report.learner_started_at != self.learner_started_at or asked not in self.pending:
            self.rejected += 1  # another learner's, one already taken, or one never asked for
            return None
        point = {
            "version": report.version,
            "env_steps": report.env_steps,
            "episodes": report.episodes,
            "success_rate": round(report.success_rate, 4),
            "success_lo": round(report.success_lo, 4),  # its 95% Wilson interval over the episodes
            "success_hi": round(report.success_hi, 4),
            "mean_return": round(report.mean_return, 3),
            "miss_rate": round(report.miss_rate, 4),
            # wall seconds this learner process had run when these weights were taken (time to a success level)
            "learner_s": round(self.asked_s.pop(asked, 0.0), 1),
        }
        self.curve.append(point)
        snapshot = self.pending.pop(asked)
        key = (point["success_rate"], point["mean_return"])
        if self.best is None or key > (self.best["success_rate"], self.best["mean_return"]):
            self.best = point
            return snapshot
        return None

    def state(self) -> dict[str, Any]:
        return {"next_at": self.next_at, "curve": list(self.curve), "best": self.best}

    def restore(self, state: dict[str, Any]) -> None:
        self.next_at = int(state.get("next_at", self.next_at))
        self.curve = list(state.get("curve", []))
        self.best = state.get("best")
