"""What every service process needs around its loop: transport, telemetry, signals, files."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

from modec.files import write_json_atomic
from modec.policies import get_builder
from modec.reporting.dashboard import Tab, layout
from modec.reporting.telemetry import RecordingTelemetry, RerunTelemetry, Telemetry
from modec.settings import RunSettings, ServiceSettings
from modec.sources import Loaded, record
from modec.wire.transport import Transport, ZenohTransport, zenoh_config

log = logging.getLogger(__name__)


def open_transport(settings: ServiceSettings) -> ZenohTransport:
    z = settings.zenoh
    return ZenohTransport(zenoh_config(z.mode, z.listen, z.connect, z.secure_profile()))


def run_figures(policy: str, learning: str = "sac") -> dict:
    """What the learner of ``policy`` reports, per schedule, in the ``learning`` mode, and the
    evaluation during training."""
    from modec.learning.eval_requests import EVAL_FIGURES
    from modec.policies.sac import learning_figures

    return {**learning_figures(get_builder(policy).figures, learning), "eval": EVAL_FIGURES}


def run_layout(settings: RunSettings, service: str, instance: str) -> list[Tab]:
    """The run's dashboard, the same in every process of the run: tabs for ``run_actors``."""
    actors = settings.run_actors or ([instance] if service == "actor" else [])
    learning = settings.run_learning or getattr(settings, "learning", "sac")  # up's children: the run's
    return layout(actors, run_figures(settings.policy, learning))


def open_telemetry(settings: RunSettings, service: str, instance: str) -> Telemetry:
    """Rerun to the viewer at ``rerun_url``, else to ``<run folder>/rerun/<service>-<instance>.rrd``.

    Every process sends the run's blueprint, so the layout applies however the files are opened.
    """
    if not settings.rerun:
        return RecordingTelemetry()
    path = settings.folder / "rerun" / f"{service}-{instance}.rrd"
    telemetry = RerunTelemetry(settings.run_id, rrd_path=path, url=settings.rerun_url)
    telemetry.send_blueprint(run_layout(settings, service, instance))
    return telemetry


def stop_on_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop``: the loop finishes its step, flushes and exits cleanly."""

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("modec").info("received signal %d, stopping", signum)
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def configure_logging(level: str) -> None:
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


class Startup:
    """How long this process took to start: seconds from its creation (the kernel's clock, so the
    interpreter's start and the imports count) to each phase, marked once each, in order. The
    services mark their own last phase (``first_step``, ``serving``); every summary part carries it."""

    def __init__(self) -> None:
        import psutil  # type: ignore[import-untyped]

        self.created = psutil.Process().create_time()
        self.phases: dict[str, float] = {}

    def mark(self, phase: str) -> None:
        if phase not in self.phases:
            self.phases[phase] = round(time.time() - self.created, 3)

    def figures(self) -> dict[str, Any]:
        """The phases, and ``ready_s``: the last one marked (the process's start-up time)."""
        last = max(self.phases.values()) if self.phases else None
        return {"phases_s": dict(self.phases), "ready_s": last}


class Heartbeats:
    """The longest gap between two beats of each named signal (a loop's turns, the messages it
    sends), counted while the last :meth:`beat` that said so found the process ``active``."""

    def __init__(self) -> None:
        self.last: dict[str, float] = {}
        self.longest: dict[str, float] = {}
        self.sections: dict[str, float] = {}
        self.active = False

    def beat(self, name: str, active: bool | None = None) -> None:
        now = time.monotonic()
        if active is not None:
            self.active = active
        last = self.last.get(name)
        if last is not None and self.active:
            self.longest[name] = max(self.longest.get(name, 0.0), now - last)
        self.last[name] = now

    @contextlib.contextmanager
    def section(self, name: str) -> Iterator[None]:
        """Time one pass of a part of the loop: the longest pass of each (while active) is reported."""
        started = time.monotonic()
        try:
            yield
        finally:
            if self.active:
                took = time.monotonic() - started
                self.sections[name] = max(self.sections.get(name, 0.0), took)

    def figures(self) -> dict[str, Any]:
        """``<name>_gap_max_s`` for each signal that beat twice while active; ``longest_s``: the
        longest pass of each timed section."""
        out: dict[str, Any] = {f"{name}_gap_max_s": round(gap, 3) for name, gap in sorted(self.longest.items())}
        out["longest_s"] = {name: round(took, 3) for name, took in sorted(self.sections.items())}
        return out


class PartFile:
    """A process's summary part, rewritten at least every ``every_s`` while it runs: a process
    killed with SIGKILL writes nothing at exit, and leaves its last part. ``path`` None: off.
    Each write carries the process's :class:`Startup` figures (``startup``) when it has one."""

    def __init__(self, path: Path | None, every_s: float = 2.0, startup: Startup | None = None) -> None:
        self.path, self.every_s, self.startup = path, every_s, startup
        self._written_at = time.monotonic()

    def maybe(self, make: Callable[[], dict]) -> None:
        """Write ``make()`` if the last write is ``every_s`` old."""
        if self.path is not None and time.monotonic() - self._written_at >= self.every_s:
            self.write(make())

    def write(self, summary: dict) -> None:
        if self.path is not None:
            write_json_atomic(self.path, {**self.stamped(summary), "running": True}, fsync=False)
            self._written_at = time.monotonic()

    def stamped(self, summary: dict) -> dict:
        return summary if self.startup is None else {**summary, "startup": self.startup.figures()}


def file_instance(settings: ServiceSettings, instance: str) -> str:
    """The instance name in a process's file names: a restarted process does not overwrite the
    log, settings and Rerun files of the one before it."""
    return f"{instance}.r{settings.restart}" if settings.restart else instance


def part_path(settings: ServiceSettings, service: str, instance: str) -> Path:
    """Where a process writes its summary part: each incarnation of an actor its own, the others one."""
    named = file_instance(settings, instance) if service == "actor" else instance
    return settings.folder / "parts" / f"{service}-{named}.json"


class Service(Protocol):
    def run(self, stop: threading.Event) -> dict: ...


def run_process(
    loaded: Loaded[ServiceSettings],
    service: str,
    instance: str,
    build: Callable[[Any, Transport, Telemetry], Service],
) -> int:
    """The process shell of a service: logging, signals, Zenoh, Rerun, run, summary part, exit code.

    The process's effective settings and their sources go to
    ``<run folder>/settings/<service>-<instance>.json``, its summary part to
    ``<run folder>/parts/<service>-<instance>.json``, rewritten every 2 s while it runs (each
    incarnation of a restarted actor keeps its own part; the learner's is cumulative).
    """
    startup = Startup()
    startup.mark("imported")
    settings = loaded.settings
    configure_logging(settings.log_level)
    named = file_instance(settings, instance)
    write_json_atomic(settings.folder / "settings" / f"{service}-{named}.json", record(service, loaded))
    stop = threading.Event()
    stop_on_signals(stop)
    telemetry = open_telemetry(settings, service, named)
    startup.mark("telemetry")
    part = PartFile(part_path(settings, service, instance), startup=startup)
    try:
        with open_transport(settings) as transport:
            startup.mark("transport")
            process = build(settings, transport, telemetry)
            startup.mark("built")
            if hasattr(process, "part"):  # the services that rewrite their part as they run
                process.part = part
            if hasattr(process, "startup"):  # they mark their own last phase (first step, serving)
                process.startup = startup
            summary = process.run(stop)
            log.info("%s %s done; closing Zenoh and Rerun", service, instance)
    finally:
        telemetry.close()
    assert part.path is not None
    write_json_atomic(part.path, part.stamped(summary))
    return 0
