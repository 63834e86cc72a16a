"""The budget service: answers each actor's requests for constraint samples."""

from __future__ import annotations

import logging
import threading
from collections import Counter

from modec.emulation.budget import DEFAULT_PRESET_BY_DEVICE, ConstraintStream, Resample, parse_spec
from modec.errors import WireError
from modec.reporting.dashboard import Style, actor_color, budget_samples_path
from modec.reporting.telemetry import Telemetry
from modec.runtime import Startup
from modec.wire.codec import decode, encode
from modec.wire.keys import Keys
from modec.wire.models import BudgetChunk, BudgetRequest
from modec.wire.transport import Transport
from services.budget.settings import BudgetSettings

log = logging.getLogger(__name__)


class BudgetService:
    """Serves ``budget/<actor_id>``: one reproducible constraint stream per actor."""

    def __init__(self, settings: BudgetSettings, transport: Transport, telemetry: Telemetry) -> None:
        self.settings, self.transport, self.telemetry = settings, transport, telemetry
        self.keys = Keys(settings.run_id)
        self._streams: dict[str, tuple[str, ConstraintStream, Resample]] = {}
        self._lock = threading.Lock()
        self.samples_sent: Counter[str] = Counter()
        self.requests_rejected = 0
        self._styled: set[str] = set()
        # every spec parsed once, at start (a trace file is read here, not per request)
        specs = {**DEFAULT_PRESET_BY_DEVICE, **settings.budget_presets}
        self._constraints = {spec: parse_spec(spec) for spec in specs.values()}
        self.startup = Startup()  # run_process sets the process's own

    def preset_for(self, actor_id: str, device: str) -> str:
        presets = self.settings.budget_presets
        name = presets.get(actor_id) or presets.get(device) or DEFAULT_PRESET_BY_DEVICE.get(device)
        if name is None:
            raise WireError(f"no budget preset for device {device!r}")
        return name

    def resample_for(self, actor_id: str, device: str) -> Resample:
        by = self.settings.resample_by
        return by.get(actor_id) or by.get(device) or self.settings.resample

    def handle(self, key: str, payload: bytes) -> bytes | None:
        """Answer one request; a bad one is counted and dropped."""
        try:
            request = decode(payload, BudgetRequest)
            if key != self.keys.budget(request.actor_id):
                raise WireError(f"request for {request.actor_id!r} arrived on {key!r}")
            with self._lock:
                if request.actor_id not in self._streams:
                    name = self.preset_for(request.actor_id, request.device)
                    stream = ConstraintStream(self._constraints[name], self.settings.seed, request.actor_id)
                    mode = self.resample_for(request.actor_id, request.device)
                    self._streams[request.actor_id] = (name, stream, mode)
                    log.info("actor %s (%s) gets budget spec %s", request.actor_id, request.device, name)
                name, stream, mode = self._streams[request.actor_id]
            values = stream.take(request.start_seq, request.count, request.full_latency_ms)
            chunk = BudgetChunk(
                actor_id=request.actor_id,
                preset=name,
                resample=mode,
                start_seq=request.start_seq,
                constraints_ms=values,
            )
        except (WireError, ValueError, OverflowError) as exc:  # pydantic's ValidationError is a ValueError
            with self._lock:
                self.requests_rejected += 1
            log.warning("dropped a budget request on %s: %s", key, exc)
            return None
        with self._lock:
            self.samples_sent[request.actor_id] += request.count
        return encode(chunk)

    def run(self, stop: threading.Event) -> dict:
        """Serve until ``stop`` is set; return the summary part."""
        queryable = self.transport.serve(self.keys.budget_all(), self.handle)
        token = self.transport.announce(self.keys.alive("budget", "main"))
        self.startup.mark("serving")
        tick = 0
        try:
            while not stop.wait(self.settings.stats_every_s):
                tick += 1
                for actor_id, count in list(self.samples_sent.items()):
                    path = budget_samples_path(actor_id)
                    if path not in self._styled:
                        self.telemetry.style({path: Style(f"{actor_id} (samples)", actor_color(actor_id))})
                        self._styled.add(path)
                    self.telemetry.scalar(path, count, {"budget_tick": tick})
        finally:
            token.close()
            queryable.close()
        return self.summary()

    def summary(self) -> dict:
        return {
            "samples_sent": sum(self.samples_sent.values()),
            "samples_sent_by_actor": dict(self.samples_sent),
            "requests_rejected": self.requests_rejected,
            "presets": {a: name for a, (name, _, _) in self._streams.items()},
            "resample": {a: mode for a, (_, _, mode) in self._streams.items()},
        }
