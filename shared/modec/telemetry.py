"""Metrics boundary (DESIGN decision 9): Rerun for real, an in-memory recording for tests.

Entity paths are ``<service>/<instance>/<group>/<metric>``; timelines are ``env_step``,
``learner_step`` and ``policy_version``. Every process of a run logs into one recording: the same
application id and recording id = run id.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

log = logging.getLogger(__name__)

APPLICATION_ID = "modec"
TIMELINES = ("env_step", "learner_step", "policy_version")


class Telemetry(Protocol):
    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        """One value at the given timeline positions."""

    def columns(self, path: str, timeline: str, steps: Sequence[int], values: Sequence[float]) -> None:
        """Many values of one metric at once (cheap per step)."""

    def close(self) -> None: ...


def entity(service: str, instance: str, group: str, metric: str) -> str:
    """The one entity-path builder."""
    return f"{service}/{instance}/{group}/{metric}"


class RerunTelemetry:
    """Logs to Rerun: to ``rrd_path`` (a file) or to a viewer at ``url``."""

    def __init__(self, run_id: str, rrd_path: Path | None = None, url: str | None = None) -> None:
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id)
        if url:
            self.rec.connect_grpc(url)
        elif rrd_path is not None:
            rrd_path.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(rrd_path))

    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        for timeline, position in times.items():
            self.rec.set_time(timeline, sequence=int(position))
        self.rec.log(path, self._rr.Scalars(float(value)))

    def columns(self, path: str, timeline: str, steps: Sequence[int], values: Sequence[float]) -> None:
        if len(steps) == 0:
            return
        self.rec.send_columns(
            path,
            indexes=[self._rr.TimeColumn(timeline, sequence=np.asarray(steps, dtype=np.int64))],
            columns=self._rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
        )

    def send_blueprint(self, actor_ids: Sequence[str]) -> None:
        self.rec.send_blueprint(default_blueprint(actor_ids))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def default_blueprint(actor_ids: Sequence[str]):  # -> rerun.blueprint.Blueprint
    """Latency and deadlines per actor on the left, learning on the right."""
    import rerun.blueprint as rrb

    actor_views = [
        rrb.Vertical(
            rrb.TimeSeriesView(origin=f"/actor/{a}/latency", name=f"{a} latency (ms)"),
            rrb.TimeSeriesView(origin=f"/actor/{a}/budget", name=f"{a} constraint & misses"),
            rrb.TimeSeriesView(origin=f"/actor/{a}/episode", name=f"{a} return & success"),
        )
        for a in actor_ids
    ]
    learner = rrb.Vertical(
        rrb.TimeSeriesView(origin="/learner/main/loss", name="losses"),
        rrb.TimeSeriesView(origin="/learner/main/train", name="entropy, alpha, Q"),
        rrb.TimeSeriesView(origin="/learner/main/system", name="updates/s, policy lag"),
    )
    return rrb.Blueprint(rrb.Horizontal(rrb.Tabs(*actor_views) if actor_views else rrb.Spatial2DView(), learner))


class RecordingTelemetry:
    """Keeps everything in memory: ``series[path]`` is a list of (timeline positions, value)."""

    def __init__(self) -> None:
        self.series: dict[str, list[tuple[dict[str, int], float]]] = defaultdict(list)
        self.closed = False

    def scalar(self, path: str, value: float, times: Mapping[str, int]) -> None:
        self.series[path].append((dict(times), float(value)))

    def columns(self, path: str, timeline: str, steps: Sequence[int], values: Sequence[float]) -> None:
        for step, value in zip(steps, values, strict=True):
            self.series[path].append(({timeline: int(step)}, float(value)))

    def close(self) -> None:
        self.closed = True
