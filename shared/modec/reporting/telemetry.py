"""Metrics boundary (docs/design.md, decision 9): Rerun for real, an in-memory recording for tests.

Entity paths are ``<service>/<instance>/<group>/<metric>``; timelines are ``env_step``,
``learner_step`` and ``policy_version``, and every value is also logged on the shared
``wall_time`` timeline. Every process of a run logs into one recording: the same application id
and recording id = run id. What is logged where, and the layout, is :mod:`modec.reporting.dashboard`.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from modec.reporting.dashboard import WALL_TIME, Style, Tab, blueprint, entity

log = logging.getLogger(__name__)

APPLICATION_ID = "modec"
__all__ = ["APPLICATION_ID", "RecordingTelemetry", "RerunTelemetry", "Telemetry", "entity"]
TIMELINES = ("env_step", "learner_step", "policy_version")


class Telemetry(Protocol):
    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        """One value at the given timeline positions (and now, on the wall-clock timeline)."""

    def columns(
        self,
        path: str,
        timeline: str,
        steps: Sequence[int],
        values: Sequence[float],
        wall_times: Sequence[float] | None = None,
    ) -> None:
        """Many values of one metric at once (cheap per step); ``wall_times`` in unix seconds."""

    def image(self, path: str, pixels: np.ndarray, times: Mapping[str, int]) -> None:
        """An RGB image (H, W, 3) uint8 at the given timeline positions (reconstructions, frames)."""

    def style(self, styles: Mapping[str, Style]) -> None:
        """Name, colour and kind (line or points) of each series, logged once."""

    def send_blueprint(self, tabs: Sequence[Tab]) -> None:
        """The dashboard layout (every process sends the same one)."""

    def close(self) -> None: ...


class RerunTelemetry:
    """Logs to Rerun: to ``rrd_path`` (a file) or to a viewer at ``url``."""

    def __init__(
        self, run_id: str, rrd_path: Path | None = None, url: str | None = None, application_id: str = APPLICATION_ID
    ) -> None:
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(application_id, recording_id=run_id)
        if url:
            self.rec.connect_grpc(url)
        elif rrd_path is not None:
            rrd_path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(rrd_path))

    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        for timeline, position in times.items():
            self.rec.set_time(timeline, sequence=int(position))
        self.rec.set_time(WALL_TIME, timestamp=time.time())
        self.rec.log(path, self._rr.Scalars(float(value)))

    def columns(
        self,
        path: str,
        timeline: str,
        steps: Sequence[int],
        values: Sequence[float],
        wall_times: Sequence[float] | None = None,
    ) -> None:
        if len(steps) == 0:
            return
        rr = self._rr
        indexes = [rr.TimeColumn(timeline, sequence=np.asarray(steps, dtype=np.int64))]
        if wall_times is not None:
            indexes.append(rr.TimeColumn(WALL_TIME, timestamp=np.asarray(wall_times, dtype=np.float64)))
        self.rec.send_columns(
            path, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64))
        )

    def image(self, path: str, pixels: np.ndarray, times: Mapping[str, int]) -> None:
        for timeline, position in times.items():
            self.rec.set_time(timeline, sequence=int(position))
        self.rec.set_time(WALL_TIME, timestamp=time.time())
        self.rec.log(path, self._rr.Image(np.ascontiguousarray(pixels)))

    def style(self, styles: Mapping[str, Style]) -> None:
        rr = self._rr
        for path, style in styles.items():
            if style.points:
                series = rr.SeriesPoints(
                    colors=[style.color], names=[style.name], markers=["circle"], marker_sizes=[style.width]
                )
            else:
                series = rr.SeriesLines(colors=[style.color], names=[style.name], widths=[style.width])
            self.rec.log(path, series, static=True)

    def send_blueprint(self, tabs: Sequence[Tab]) -> None:
        self.rec.send_blueprint(blueprint(tabs))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


class RecordingTelemetry:
    """Keeps everything in memory: ``series[path]`` is a list of (timeline positions, value)."""

    def __init__(self) -> None:
        self.series: dict[str, list[tuple[dict[str, int], float]]] = defaultdict(list)
        self.images: dict[str, list[tuple[dict[str, int], np.ndarray]]] = defaultdict(list)
        self.styles: dict[str, Style] = {}
        self.tabs: list[Tab] = []
        self.closed = False

    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        self.series[path].append((dict(times), float(value)))

    def columns(
        self,
        path: str,
        timeline: str,
        steps: Sequence[int],
        values: Sequence[float],
        wall_times: Sequence[float] | None = None,
    ) -> None:
        for step, value in zip(steps, values, strict=True):
            self.series[path].append(({timeline: int(step)}, float(value)))

    def image(self, path: str, pixels: np.ndarray, times: Mapping[str, int]) -> None:
        self.images[path].append((dict(times), np.array(pixels)))

    def style(self, styles: Mapping[str, Style]) -> None:
        self.styles.update(styles)

    def send_blueprint(self, tabs: Sequence[Tab]) -> None:
        self.tabs = list(tabs)

    def close(self) -> None:
        self.closed = True
