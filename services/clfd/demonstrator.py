"""The demonstrator service (``modec clfd demonstrator``): Meta-World's scripted expert, streamed as demonstrations."""

from __future__ import annotations

import logging
import secrets
import threading
import time

from modec.clfd.demos import (
    DemoRecord,
    record_demonstrations,
    to_message,
)
from modec.envs import assign_tasks, resolve_tasks
from modec.errors import ModecError, TransportError
from modec.reporting.dashboard import entity
from modec.reporting.telemetry import Telemetry
from modec.sources import Loaded
from modec.wire.codec import encode
from modec.wire.keys import Keys
from modec.wire.transport import Transport
from services.clfd.runtime import DEMONSTRATOR, LEARNER, run_role
from services.clfd.settings import (
    ClfdDemonstratorSettings,
)

log = logging.getLogger("modec.clfd")


class ClfdDemonstratorService:
    """Plays the scripted expert on its tasks, one task after another, and publishes every demonstration."""

    def __init__(self, settings: ClfdDemonstratorSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        self.keys = Keys(settings.run_id)
        self.task_names = resolve_tasks(settings.tasks)
        self.task_ids = assign_tasks(self.task_names, settings.n_actors, settings.actor_index, "partition")
        self.incarnation = secrets.token_hex(4)
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, dict[str, int]] = {}

    def _wait_for_learner(self, stop: threading.Event) -> None:
        """Publication is not durable: wait for the learner's token (it subscribes before announcing)."""
        deadline = time.monotonic() + self.s.learner_timeout_s
        while not self.transport.alive(self.keys.alive(LEARNER, "main"), timeout=1.0):
            if time.monotonic() > deadline:
                raise TransportError(f"no CLfD learner on run {self.s.run_id!r} within {self.s.learner_timeout_s:g} s")
            if stop.wait(0.2):
                return

    def run(self, stop: threading.Event) -> dict:
        token = self.transport.announce(self.keys.alive(DEMONSTRATOR, self.s.actor_id))
        key = self.keys.demonstrations(self.s.actor_id)
        seed = self.s.seed * 1000 + self.s.actor_index
        try:
            self._wait_for_learner(stop)
            for task_id in self.task_ids:
                name = self.task_names[task_id]

                def publish(demo: DemoRecord, name: str = name) -> None:
                    seq = sum(self.sent.values())
                    self.transport.put(key, encode(to_message(demo, self.s.actor_id, self.incarnation, seq)))
                    self.sent[name] = self.sent.get(name, 0) + 1
                    times = {"env_step": seq}
                    self.telemetry.scalar(entity(DEMONSTRATOR, self.s.actor_id, "demo", "steps"), demo.steps, times)
                    log.info("sent demonstration %d of %s (%d steps)", seq, name, demo.steps)

                try:
                    _, self.dropped[name] = record_demonstrations(
                        self.task_names,
                        task_id,
                        self.s.demos_per_task,
                        seed,
                        self.s.demo.config(),
                        on_record=publish,
                        should_stop=stop.is_set,
                    )
                except ValueError as exc:
                    raise ModecError(str(exc)) from exc
            stop.wait()  # stay connected until stopped: what was sent is not lost with the session
        finally:
            token.close()
        return {"actor_id": self.s.actor_id, "sent": self.sent, "dropped": self.dropped}


def run_demonstrator(loaded: Loaded[ClfdDemonstratorSettings]) -> int:
    return run_role(loaded, DEMONSTRATOR, loaded.settings.actor_id, ClfdDemonstratorService)
