"""Flow control (DESIGN decision 7): the learner owns the replay ratio and grants actors credits.

An actor may take env steps up to its cumulative grant. The learner grants more only while the
collected total stays within what its updates justify at the configured replay ratio
(``updates / replay_ratio``, and at least ``learning_starts`` before learning starts) plus one
credit chunk per active actor of headroom, so a slow learner holds actors back instead of flooding
the buffer, and neither side waits on the other (updates are due only once steps arrive).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class CreditController:
    replay_ratio: float
    learning_starts: int
    chunk: int
    granted: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.replay_ratio <= 0 or self.chunk < 1:
            raise ValueError("replay_ratio must be > 0 and chunk >= 1")

    def allowed_total(self, updates: int, n_active: int) -> float:
        """Env steps the fleet may have collected, given ``updates`` done so far."""
        # headroom: a chunk per actor, plus the steps one update needs (else a tiny chunk deadlocks)
        headroom = self.chunk * n_active + math.ceil(1 / self.replay_ratio)
        return max(float(self.learning_starts), updates / self.replay_ratio) + headroom

    def updates_due(self, received_total: int, buffer_size: int) -> int:
        """Total updates that should have been done once ``received_total`` steps arrived."""
        if buffer_size < self.learning_starts:
            return 0
        return int(received_total * self.replay_ratio)

    def grant(
        self, progress: dict[str, int], updates: int, active: set[str], received_total: int | None = None
    ) -> dict[str, int]:
        """New cumulative grants (only the streams whose grant grew).

        ``progress[s]``: env steps stream ``s`` is known to have taken (received, or reported by
        the actor if more: a lost batch must not stall it). ``received_total``: transitions the
        learner holds from every stream, finished ones included (default: the sum of progress).
        """
        collected = sum(progress.values()) if received_total is None else received_total
        allowed = self.allowed_total(updates, len(active))
        outstanding = sum(max(0, self.granted.get(a, 0) - progress.get(a, 0)) for a in active)
        budget = allowed - collected - outstanding
        changed: dict[str, int] = {}
        # the stream granted least so far goes first, so every actor progresses at the same pace
        for actor in sorted(active, key=lambda a: (self.granted.get(a, 0), a)):
            done = progress.get(actor, 0)
            left = max(0, self.granted.get(actor, 0) - done)
            if left > self.chunk // 2:
                continue
            want = self.chunk - left
            give = min(want, int(budget))
            if give < min(want, max(1, self.chunk // 4)):
                break  # too little to be worth a message: wait until the learner catches up
            self.granted[actor] = max(self.granted.get(actor, 0), done) + give
            budget -= give
            changed[actor] = self.granted[actor]
        return changed
