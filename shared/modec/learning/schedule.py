"""When one part of a policy is trained: the :class:`Schedule` every learner and the flow control share."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from modec.sac.config import SACConfig
from modec.sac.learning import SAC_COLUMNS


@dataclass(frozen=True)
class Schedule:
    """When one part of a policy is trained: a rate, a minibatch size, the columns, the phase.

    ``ratio`` is gradient updates per env step received by the learner (the seed's "train
    frequency 12, one gradient step" is 1/12). Updates are due once the replay holds
    ``learning_starts`` rows, counted over the env steps in ``[start_step, stop_step)``, so a
    schedule can run all along, or only in its phase.
    """

    name: str
    ratio: float
    batch_size: int
    learning_starts: int
    columns: tuple[str, ...]
    networks: tuple[str, ...] = ()
    start_step: int = 0
    stop_step: int | None = None

    def __post_init__(self) -> None:
        if self.ratio <= 0 or self.batch_size < 1 or self.learning_starts < 0:
            raise ValueError(f"schedule {self.name}: ratio > 0, batch_size >= 1 and learning_starts >= 0 needed")

    def due(self, received_total: int, replay_size: int) -> int:
        """Total updates this schedule should have done once ``received_total`` steps arrived."""
        if replay_size < self.learning_starts:
            return 0
        end = received_total if self.stop_step is None else min(received_total, self.stop_step)
        return max(0, int((end - self.start_step) * self.ratio))

    def covered(self, done: int) -> float:
        """Env steps through which ``done`` updates keep this schedule up to date."""
        if self.stop_step is not None and done >= self.due(self.stop_step, self.learning_starts):
            return math.inf  # its phase is over: it no longer holds the actors back
        return self.start_step + done / self.ratio

    def describe(self) -> dict[str, Any]:
        return {
            "ratio": self.ratio,
            "batch_size": self.batch_size,
            "learning_starts": self.learning_starts,
            "columns": list(self.columns),
            "networks": list(self.networks),
            "start_step": self.start_step,
            "stop_step": self.stop_step,
        }


def sac_schedule(
    name: str,
    sac: SACConfig,
    extra_columns: Sequence[str] = (),
    networks: Sequence[str] = ("actor", "critic", "log_alpha"),
) -> Schedule:
    """The schedule of a SAC update at ``--sac.*``'s rate, minibatch and start, on SAC's columns
    (obs, action, reward, next_obs, terminated) plus ``extra_columns`` (e.g. the executed mask
    the actor is conditioned on)."""
    return Schedule(
        name,
        sac.replay_ratio,
        sac.batch_size,
        sac.learning_starts,
        (*SAC_COLUMNS, *extra_columns, *(("task_id",) if sac.alpha_per_task else ())),
        tuple(networks),
    )


def after_sac(sac: SACConfig, batch_size: int) -> int:
    """When a schedule beside SAC's may start: once the replay holds its minibatch and SAC has started."""
    return max(batch_size, sac.learning_starts)
