"""Flow control (docs/design.md, decision 7): the learner owns the replay ratio and grants actors credits.

An actor may take env steps up to its cumulative grant. The learner grants more only while the
collected total stays within what its updates justify (every schedule of its policy up to date:
``done / ratio`` for each, and at least the largest ``learning_starts`` before learning starts)
plus one credit chunk per active actor of headroom, so a slow learner holds actors back instead
of flooding the buffer, and neither side waits on the other (updates are due only once steps
arrive).

A restart leaves a debt (issue 24): the steps the actors took beyond their grants while the
learner was down (``--offline-steps``), and those whose updates died with the learner after its
last checkpoint. Charging it at once would stop the fleet until the learner has paid it (a
minute, measured). Instead the debt is *spread*: it is exempt from the credit check at first, and
the exemption shrinks by one step for every ``debt_spread`` steps collected afterwards, so the
fleet collects at once, at about ``debt_spread / (debt_spread + 1)`` of the learner's pace, until
the learner has caught up. The updates due never change: the ratio is paid in full, only later.
``debt_spread`` 0 charges the debt at once (the fleet waits).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from modec.learning.schedule import Schedule


@dataclass(frozen=True)
class TrainingPlan:
    """A policy's schedules taken together: what is due, and how far the updates done reach."""

    schedules: tuple[Schedule, ...]

    def __post_init__(self) -> None:
        if not self.schedules:
            raise ValueError("a training plan needs at least one schedule")

    @property
    def learning_starts(self) -> int:
        return max(s.learning_starts for s in self.schedules)

    @property
    def steps_per_update(self) -> int:
        """Env steps the slowest schedule needs per update (so a tiny chunk cannot deadlock)."""
        return max(math.ceil(1 / s.ratio) for s in self.schedules)

    def due(self, received_total: int, replay_size: int) -> dict[str, int]:
        """Total updates each schedule should have done once ``received_total`` steps arrived."""
        return {s.name: s.due(received_total, replay_size) for s in self.schedules}

    def covered(self, done: Mapping[str, int]) -> float:
        """Env steps through which the updates ``done`` keep every schedule up to date."""
        return min(s.covered(done.get(s.name, 0)) for s in self.schedules)


def progress_of(received: int, reported_env_step: int, granted: int) -> int:
    """Env steps an actor stream is known to have taken: what arrived, or what it reports if more
    (a lost batch must not stall it), never above its grant (a wild report cannot inflate it)."""
    return max(received, min(reported_env_step, granted))


@dataclass
class CreditController:
    plan: TrainingPlan
    chunk: int
    granted: dict[str, int] = field(default_factory=dict)
    debt_spread: float = 4.0
    exempt: float = 0.0  # env steps of debt not (yet) charged against the grants
    debt_steps: int = 0  # all the debt found, for the summary
    _collected: int | None = None  # what had arrived at the last grant

    def __post_init__(self) -> None:
        if self.chunk < 1:
            raise ValueError("chunk must be >= 1")
        if self.debt_spread < 0:
            raise ValueError("debt_spread must be >= 0")

    def forgive(self, steps: float) -> None:
        """``steps`` collected whose updates are owed all at once (a restart): spread their debt."""
        if steps > 0:
            self.debt_steps += int(steps)
            if self.debt_spread > 0:
                self.exempt += steps

    def owed_at_resume(self, done: Mapping[str, int], received_total: int) -> float:
        """Steps that arrived beyond what the updates ``done`` cover (the learner's restart debt)."""
        return max(0.0, received_total - max(float(self.plan.learning_starts), self.plan.covered(done)))

    def allowed_total(self, done: Mapping[str, int], n_active: int) -> float:
        """Env steps the fleet may have collected, given the updates ``done`` so far."""
        headroom = self.chunk * n_active + self.plan.steps_per_update
        return max(float(self.plan.learning_starts), self.plan.covered(done)) + headroom

    def grant(
        self,
        progress: dict[str, int],
        done: Mapping[str, int],
        active: set[str],
        received_total: int | None = None,
    ) -> dict[str, int]:
        """New cumulative grants (only the streams whose grant grew).

        ``progress[s]``: env steps stream ``s`` is known to have taken (:func:`progress_of`).
        ``received_total``: transitions the learner holds from every stream, finished ones
        included (default: the sum of progress).
        """
        collected = sum(progress.values()) if received_total is None else received_total
        if self._collected is not None and self.exempt > 0 and self.debt_spread > 0:
            self.exempt = max(0.0, self.exempt - max(0, collected - self._collected) / self.debt_spread)
        self._collected = collected
        for stream in active:  # steps beyond a grant: taken while the learner was down
            beyond = progress.get(stream, 0) - self.granted.get(stream, 0)
            if beyond > 0:
                self.forgive(beyond)
                self.granted[stream] = progress[stream]  # taken already: counted once
        collected -= int(self.exempt)
        allowed = self.allowed_total(done, len(active))
        outstanding = sum(max(0, self.granted.get(a, 0) - progress.get(a, 0)) for a in active)
        budget = allowed - collected - outstanding
        changed: dict[str, int] = {}
        # the stream granted least so far goes first, so every actor progresses at the same pace
        for actor in sorted(active, key=lambda a: (self.granted.get(a, 0), a)):
            done_steps = progress.get(actor, 0)
            left = max(0, self.granted.get(actor, 0) - done_steps)
            if left > self.chunk // 2:
                continue
            want = self.chunk - left
            give = min(want, int(budget) if math.isfinite(budget) else want)
            if give < min(want, max(1, self.chunk // 4)):
                break  # too little to be worth a message: wait until the learner catches up
            self.granted[actor] = max(self.granted.get(actor, 0), done_steps) + give
            budget -= give
            changed[actor] = self.granted[actor]
        return changed

    def debt(self) -> dict[str, float]:
        """The restart debt found in all (env steps) and what is still exempt from the credit check."""
        return {"steps": self.debt_steps, "exempt_now": round(self.exempt, 1), "spread": self.debt_spread}

    def resend(self, active: Sequence[str]) -> dict[str, int]:
        """Every current grant of ``active`` streams (grants are cumulative: repeats are harmless)."""
        return {s: self.granted[s] for s in active if s in self.granted}
