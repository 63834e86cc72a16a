"""Fault injection for ``modec up --chaos``: which process to kill, and when.

A spec is a comma list of ``kill:<process>@<when>``: SIGKILL that process (``learner``,
``budget``, ``evaluator`` or an actor id such as ``xavier-0``) when

* ``<seconds>`` (or ``<seconds>s``) have passed since the run started, e.g. ``kill:learner@40``;
* ``<N>steps`` env steps are taken: by that actor (its processes together) for an actor, by every
  actor of the run together for another process, as their stats tell ``modec up`` (about every
  second), e.g. ``kill:xavier-0@600steps,kill:learner@1800steps``. A point in the run's progress
  is the same on any machine, a number of seconds is not: on a slow one the actors may not even
  have started stepping by then.

A process killed is the one running under that name at that moment (a restarted one, if it was
restarted before).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

from modec.errors import ConfigError

ACTIONS = ("kill",)
_EVENT = re.compile(r"(?P<action>[a-z]+):(?P<target>[A-Za-z0-9_\-.]+)@(?P<at>[0-9]+(\.[0-9]+)?)(?P<unit>s|steps)?")
_FORM = "kill:<process>@<seconds> or kill:<process>@<N>steps, e.g. kill:learner@40 or kill:learner@1800steps"


@dataclass(frozen=True)
class ChaosEvent:
    """``at_s`` seconds into the run, or (``at_s`` None) once ``at_steps`` env steps are taken."""

    action: str
    target: str
    at_s: float | None
    at_steps: int | None = None

    def __str__(self) -> str:
        at = f"{self.at_s:g}" if self.at_s is not None else f"{self.at_steps}steps"
        return f"{self.action}:{self.target}@{at}"

    def due(self, elapsed_s: float, steps: int) -> bool:
        """Whether it is time: ``elapsed_s`` since the run started, ``steps`` taken (as defined above)."""
        if self.at_s is not None:
            return elapsed_s >= self.at_s
        return self.at_steps is not None and steps >= self.at_steps


def parse_chaos(spec: str, processes: Iterable[str]) -> list[ChaosEvent]:
    """The events of ``spec``: those in seconds in time order, then those in steps in step order;
    ConfigError naming the entry that is wrong."""
    known = sorted(processes)
    events = []
    for entry in (e.strip() for e in spec.split(",")):
        if not entry:
            continue
        match = _EVENT.fullmatch(entry)
        if match is None:
            raise ConfigError(f"--chaos entry {entry!r} must look like {_FORM}")
        action, target, at = match["action"], match["target"], float(match["at"])
        if action not in ACTIONS:
            raise ConfigError(f"--chaos entry {entry!r}: unknown action {action!r}; one of {', '.join(ACTIONS)}")
        if target not in known:
            raise ConfigError(f"--chaos entry {entry!r}: no process {target!r} in this run; one of {known}")
        if match["unit"] == "steps":
            if not at.is_integer() or at < 1:
                raise ConfigError(f"--chaos entry {entry!r}: the steps must be a whole number > 0")
            events.append(ChaosEvent(action, target, None, int(at)))
            continue
        if not math.isfinite(at) or at <= 0:
            raise ConfigError(f"--chaos entry {entry!r}: the time must be > 0 seconds")
        events.append(ChaosEvent(action, target, at))
    return sorted(events, key=lambda e: (e.at_s is None, e.at_s or 0.0, e.at_steps or 0))


def backoff_s(restart: int, first_s: float = 0.5, cap_s: float = 10.0) -> float:
    """Wait before restart number ``restart`` (1-based): doubling from ``first_s``, at most ``cap_s``
    (or ``first_s``, if that is longer)."""
    return min(max(cap_s, first_s), first_s * 2 ** (restart - 1))
