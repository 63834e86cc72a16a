"""Progress lines: a bar for long offline commands (mining frames, training encoders), and the
fleet's line of ``modec up`` (every actor's steps and misses, the learner's updates and phase).

On a terminal the bar redraws one line; otherwise (a log file, CI) it writes a line at every tenth
of the way, so logs stay short.
"""

from __future__ import annotations

import logging
import sys
import time
from typing import TextIO

from modec.emulation.chaos import ChaosEvent
from modec.wire.codec import decode_or_none
from modec.wire.keys import actor_id_of
from modec.wire.models import ActorStats, LearnerStats
from modec.wire.transport import Sample

log = logging.getLogger(__name__)


class ProgressBar:
    def __init__(self, total: int, label: str, stream: TextIO | None = None, width: int = 30) -> None:
        self.total, self.label, self.width = max(1, total), label, width
        self.stream = stream if stream is not None else sys.stderr
        self.interactive = self.stream.isatty()
        self.started = time.monotonic()
        self._tenth = -1

    def update(self, done: int, note: str = "") -> None:
        share = min(1.0, done / self.total)
        elapsed = time.monotonic() - self.started
        eta = elapsed / share - elapsed if share > 0 else float("nan")
        filled = int(share * self.width)
        line = (
            f"{self.label} [{'#' * filled}{'.' * (self.width - filled)}] {done}/{self.total} "
            f"{elapsed:.0f}s elapsed, {eta:.0f}s left {note}"
        ).rstrip()
        if self.interactive:
            self.stream.write("\r" + line + "\033[K")
        elif int(share * 10) > self._tenth:
            self._tenth = int(share * 10)
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.interactive:
            self.stream.write("\n")
            self.stream.flush()


class FleetProgress:
    """Latest stats of every actor and of the learner, as one line (``modec up``'s progress line)."""

    def __init__(self, actor_ids: list[str]) -> None:
        self.actors: dict[str, ActorStats] = {}
        self.learner: LearnerStats | None = None
        self.learner_at = 0.0  # monotonic time the latest learner stats came
        self.rejected = 0  # stats messages dropped
        self.actor_ids = actor_ids
        self._steps: dict[tuple[str, str], int] = {}  # (actor id, incarnation) -> env steps it reported last

    def steps(self, actor_id: str | None = None) -> int:
        """Env steps taken by ``actor_id``'s processes together (None: by every actor of the run), as
        their stats said: a restarted actor's earlier processes count with what they reported last."""
        wanted = self.actor_ids if actor_id is None else [actor_id]
        return sum(n for (actor, _), n in self._steps.items() if actor in wanted)

    def due(self, event: ChaosEvent, elapsed_s: float) -> bool:
        """Whether a fault is due: its seconds passed, or its steps taken (an actor's own for an
        actor, every actor's together for another process)."""
        return event.due(elapsed_s, self.steps(event.target if event.target in self.actor_ids else None))

    def take(self, samples_actor: list[Sample], samples_learner: list[Sample]) -> None:
        for sample in samples_actor:
            st = decode_or_none(sample.payload, ActorStats, sample.key)
            if st is not None and st.actor_id != actor_id_of(sample.key):
                log.warning("dropped stats of %r that arrived on %s", st.actor_id, sample.key)
                st = None
            if st is None:
                self.rejected += 1
            else:
                self.actors[st.actor_id] = st
                stream = (st.actor_id, st.incarnation)
                self._steps[stream] = max(self._steps.get(stream, 0), st.env_step)
        for sample in samples_learner:
            if (ln := decode_or_none(sample.payload, LearnerStats, sample.key)) is not None:
                self.learner, self.learner_at = ln, time.monotonic()
            else:
                self.rejected += 1

    def line(self, elapsed: float) -> str:
        parts = [f"[{elapsed:6.0f}s]"]
        for actor_id in self.actor_ids:
            st = self.actors.get(actor_id)
            if st is None:
                parts.append(f"{actor_id} starting")
            else:
                miss = st.deadline_misses / st.env_step if st.env_step else 0.0
                parts.append(f"{actor_id} {st.env_step}/{st.target_env_steps} miss {miss:.0%}")
        if self.learner:
            ln = self.learner
            parts.append(f"learner {ln.updates} upd ({ln.updates_per_s:.0f}/s) v{ln.policy_version}")
            if ln.phase:
                parts.append(ln.phase)
        return " | ".join(parts)
