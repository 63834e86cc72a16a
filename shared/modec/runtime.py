"""What every service process needs around its loop: transport, telemetry, signals, files."""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from typing import Any, Protocol

from modec.dashboard import Tab, layout
from modec.files import write_json_atomic
from modec.policies import get_builder
from modec.settings import RunSettings, ServiceSettings
from modec.sources import Loaded, record
from modec.telemetry import RecordingTelemetry, RerunTelemetry, Telemetry
from modec.transport import Transport, ZenohTransport, zenoh_config

log = logging.getLogger(__name__)


def open_transport(settings: ServiceSettings) -> ZenohTransport:
    z = settings.zenoh
    return ZenohTransport(zenoh_config(z.mode, z.listen, z.connect))


def run_figures(policy: str) -> dict:
    """What the learner of ``policy`` reports, per schedule, and the evaluation during training."""
    from modec.training_eval import EVAL_FIGURES

    return {**get_builder(policy).figures, "eval": EVAL_FIGURES}


def run_layout(settings: RunSettings, service: str, instance: str) -> list[Tab]:
    """The run's dashboard, the same in every process of the run: tabs for ``run_actors``."""
    actors = settings.run_actors or ([instance] if service == "actor" else [])
    return layout(actors, run_figures(settings.policy))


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
    ``<run folder>/parts/<service>-<instance>.json``.
    """
    settings = loaded.settings
    configure_logging(settings.log_level)
    write_json_atomic(settings.folder / "settings" / f"{service}-{instance}.json", record(service, loaded))
    stop = threading.Event()
    stop_on_signals(stop)
    telemetry = open_telemetry(settings, service, instance)
    try:
        with open_transport(settings) as transport:
            summary = build(settings, transport, telemetry).run(stop)
            log.info("%s %s done; closing Zenoh and Rerun", service, instance)
    finally:
        telemetry.close()
    write_json_atomic(settings.folder / "parts" / f"{service}-{instance}.json", summary)
    return 0
