"""The CLfD learner service (``modec clfd learner``): learns each task once its demonstrations are in,
publishes the generator.
"""

from __future__ import annotations

import logging
import threading
import time

import torch

from modec.clfd.demos import (
    DemoRecord,
)
from modec.clfd.stream import ContinualGenerator, DemoInbox
from modec.files import write_json_atomic
from modec.reporting.dashboard import Style, actor_color, entity
from modec.reporting.telemetry import Telemetry
from modec.sources import Loaded
from modec.wire.codec import encode
from modec.wire.keys import Keys
from modec.wire.transport import Transport
from services.clfd.runtime import LEARNER, run_role
from services.clfd.settings import (
    ClfdLearnerSettings,
)

log = logging.getLogger("modec.clfd")


class ClfdLearnerService:
    """Subscribes to every actor's demonstrations, learns each task once it has enough, publishes the generator."""

    def __init__(self, settings: ClfdLearnerSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.s, self.transport, self.telemetry = settings, transport, telemetry
        torch.set_num_threads(settings.torch_threads)
        self.keys = Keys(settings.run_id)
        self.inbox = DemoInbox(settings.demos_per_task)
        self.generator = ContinualGenerator(
            settings.net.config(), settings.net.method, settings.seed, settings.demo.config()
        )
        self.folder = settings.folder / "learner"
        self.started_at = time.time()
        self.latest: bytes | None = None  # the newest generator, encoded (answers late joiners' queries)
        self.refused: dict[str, str] = {}
        self.learner_step = 0
        self._logged_counts: dict[str, int] = {}

    def run(self, stop: threading.Event) -> dict:
        demos = self.transport.subscribe(self.keys.demonstrations_all())
        queryable = self.transport.serve(self.keys.generator_weights(), lambda _key, _payload: self.latest)
        token = self.transport.announce(self.keys.alive(LEARNER, "main"))
        try:
            while not stop.is_set():
                sample = demos.get(timeout=0.1)
                for s in ([sample] if sample is not None else []) + demos.drain():
                    self.inbox.offer(s.payload, s.key)
                self._log_counts()
                ready = self.inbox.take()
                if ready is not None:
                    self._learn(*ready, stop)
        finally:
            token.close()
            queryable.close()
            demos.close()
        return self.summary()

    def _log_counts(self) -> None:
        counts = self.inbox.counts()
        if counts == self._logged_counts:
            return
        self._logged_counts = counts
        for name, value in counts.items():
            self.telemetry.scalar(
                entity(LEARNER, "main", "demonstrations", name), value, {"learner_step": self.learner_step}
            )

    def _learn(self, name: str, records: list[DemoRecord], stop: threading.Event) -> None:
        log.info("learning %s from %d demonstrations (task %d)", name, len(records), len(self.generator.prepared) + 1)
        loss_path = entity(LEARNER, "main", "loss", name)
        self.telemetry.style({loss_path: Style(f"{name} loss", actor_color(name))})
        offset = self.learner_step

        def on_step(done: int, loss: float | None) -> None:
            self.learner_step = offset + done
            if loss is not None:
                self.telemetry.scalar(loss_path, loss, {"learner_step": self.learner_step})

        try:
            row = self.generator.learn(records, on_step, stop.is_set)
        except ValueError as exc:  # to_task / equilibrium_offset: this task cannot be learned as a goal attractor
            self.refused[name] = str(exc)
            log.warning("refused task %s: %s", name, exc)
            return
        message = self.generator.message(self.started_at)
        for task, value in zip(self.generator.task_names, row, strict=True):
            self.telemetry.scalar(entity(LEARNER, "main", "dtw", task), value, {"policy_version": message.version})
        self.generator.save(self.folder)
        write_json_atomic(self.folder / "summary.json", self.summary(), fsync=False)
        self.latest = encode(message)
        self.transport.put(self.keys.generator_weights(), self.latest)
        log.info("published generator version %d: %s, DTW %s", message.version, self.generator.task_names, row)

    def summary(self) -> dict:
        return {**self.generator.summary(), "demonstrations": self.inbox.counts(), "refused": self.refused}


def run_learner(loaded: Loaded[ClfdLearnerSettings]) -> int:
    return run_role(loaded, LEARNER, "main", ClfdLearnerService)
