"""Fault injection for ``modec up --chaos``: which process to kill, and when.

A spec is a comma list of ``kill:<process>@<seconds>``: SIGKILL that process (``learner``,
``budget``, ``evaluator`` or an actor id such as ``xavier-0``) so many seconds after the run
started; e.g. ``kill:xavier-0@20,kill:learner@40,kill:budget@60``. A process killed is the one
running under that name at that moment (a restarted one, if it was restarted before).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass

from modec.errors import ConfigError

ACTIONS = ("kill",)
_EVENT = re.compile(r"(?P<action>[a-z]+):(?P<target>[A-Za-z0-9_\-.]+)@(?P<at>[0-9]+(\.[0-9]+)?)")


@dataclass(frozen=True)
class ChaosEvent:
    action: str
    target: str
    at_s: float

    def __str__(self) -> str:
        return f"{self.action}:{self.target}@{self.at_s:g}"


def parse_chaos(spec: str, processes: Iterable[str]) -> list[ChaosEvent]:
    """The events of ``spec``, in time order; ConfigError naming the entry that is wrong."""
    known = sorted(processes)
    events = []
    for entry in (e.strip() for e in spec.split(",")):
        if not entry:
            continue
        match = _EVENT.fullmatch(entry)
        if match is None:
            raise ConfigError(f"--chaos entry {entry!r} must look like kill:<process>@<seconds>, e.g. kill:learner@40")
        action, target, at_s = match["action"], match["target"], float(match["at"])
        if action not in ACTIONS:
            raise ConfigError(f"--chaos entry {entry!r}: unknown action {action!r}; one of {', '.join(ACTIONS)}")
        if target not in known:
            raise ConfigError(f"--chaos entry {entry!r}: no process {target!r} in this run; one of {known}")
        if not math.isfinite(at_s) or at_s <= 0:
            raise ConfigError(f"--chaos entry {entry!r}: the time must be > 0 seconds")
        events.append(ChaosEvent(action, target, at_s))
    return sorted(events, key=lambda e: e.at_s)


def backoff_s(restart: int, first_s: float = 0.5, cap_s: float = 10.0) -> float:
    """Wait before restart number ``restart`` (1-based): doubling from ``first_s``, at most ``cap_s``."""
    return min(cap_s, first_s * 2 ** (restart - 1))
