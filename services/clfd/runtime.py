"""The CLfD services' process shell and dashboard (one blueprint in every process of a stream)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

from modec.files import write_json_atomic
from modec.reporting.dashboard import Plot, Tab, actor_tab, entity
from modec.reporting.telemetry import RecordingTelemetry, RerunTelemetry, Telemetry
from modec.runtime import configure_logging, open_transport, stop_on_signals
from modec.settings import ServiceSettings
from modec.sources import Loaded, record

log = logging.getLogger("modec.clfd")

LEARNER, DEMONSTRATOR, DRIVER = "clfd_learner", "clfd_demonstrator", "clfd_driver"


def stream_tabs(driver_ids: Sequence[str]) -> list[Tab]:
    """The stream's dashboard, the same in every process: per driver an actor's tab plus its final distances,
    and the learner's tab."""
    tabs = []
    for driver_id in driver_ids:
        driver = actor_tab(driver_id)
        final = entity("actor", driver_id, "episode", "final_distance_m")
        tabs.append(Tab(driver.name, (*driver.plots, Plot(f"{driver_id}: final distance to goal (m)", (final,)))))
    learner = Tab(
        "clfd learner",
        (
            Plot("training loss per task (eq. 3.10 + regulariser)", (f"{LEARNER}/main/loss/**",)),
            Plot("DTW error per task after each learned task (m, path sum)", (f"{LEARNER}/main/dtw/**",)),
            Plot("demonstrations received, rejected, duplicate", (f"{LEARNER}/main/demonstrations/**",)),
        ),
    )
    return [*tabs, learner]


def open_clfd_telemetry(settings: ServiceSettings, service: str, instance: str) -> Telemetry:
    if not settings.rerun:
        return RecordingTelemetry()
    path = settings.folder / "rerun" / f"{service}-{instance}.rrd"
    telemetry = RerunTelemetry(settings.run_id, rrd_path=path, url=settings.rerun_url)
    telemetry.send_blueprint(stream_tabs(settings.run_actors or ["driver-0"]))
    return telemetry


def run_role(loaded: Loaded, service: str, instance: str, build: Callable[..., Any]) -> int:
    """The process shell of one service: logging, settings record, signals, Zenoh, Rerun, its summary part.

    (:func:`modec.runtime.run_process` is modec up's: it sends the SAC run's dashboard.)"""
    settings = loaded.settings
    configure_logging(settings.log_level)
    write_json_atomic(settings.folder / "settings" / f"{service}-{instance}.json", record(service, loaded))
    stop = threading.Event()
    stop_on_signals(stop)
    telemetry = open_clfd_telemetry(settings, service, instance)
    try:
        with open_transport(settings) as transport:
            summary = build(settings, transport, telemetry).run(stop)
    finally:
        telemetry.close()
    write_json_atomic(settings.folder / "parts" / f"{service}-{instance}.json", summary)
    return 0
