"""Per-step actor metrics, buffered and sent to telemetry as columns (paths: modec.reporting.dashboard)."""

from __future__ import annotations

import time
from collections import defaultdict, deque

import numpy as np

from modec.acting.rollout import StepRecord
from modec.emulation.devices import COMPONENTS
from modec.reporting.dashboard import MISS_RATE_WINDOW, actor_paths, actor_styles
from modec.reporting.telemetry import Telemetry
from modec.reservoir import Recent, Reservoir


class ActorMetrics:
    """Collects per-step figures for Rerun and keeps the latencies for the summary."""

    def __init__(self, telemetry: Telemetry, actor_id: str) -> None:
        self.telemetry, self.actor_id = telemetry, actor_id
        self.paths = actor_paths(actor_id)
        telemetry.style(actor_styles(actor_id))
        # path -> (env steps, values, wall times)
        self._columns: dict[str, tuple[list[int], list[float], list[float]]] = defaultdict(lambda: ([], [], []))
        self._recent_misses: deque[bool] = deque(maxlen=MISS_RATE_WINDOW)
        # bounded whatever the run's length: a sample of every step's latency, the newest versions
        self.total_latency_ms = Reservoir(100_000)
        self.component_sums: dict[str, float] = dict.fromkeys(COMPONENTS, 0.0)
        self.decisions = 0
        self.weight_apply_ms: Recent[int, float] = Recent(1000)  # pushed version -> publish-to-apply delay
        self.weight_applied_at: Recent[int, float] = Recent(1000)  # pushed version -> unix time applied

    def _add(self, metric: str, step: int, value: float, now: float) -> None:
        steps, values, times = self._columns[self.paths[metric]]
        steps.append(step)
        values.append(value)
        times.append(now)

    def record(self, r: StepRecord) -> None:
        now = time.time()
        latency = r.latency.as_dict()
        stacked = 0.0
        for component in COMPONENTS:
            stacked += latency[component]
            self._add(f"stack_{component}", r.env_step, stacked, now)
            self._add(f"{component}_ms", r.env_step, latency[component], now)
        self._add("constraint_ms", r.env_step, r.constraint_ms, now)
        if r.deadline_miss:  # marked where it happens: at the latency that missed
            self._add("deadline_miss", r.env_step, r.latency.total_ms, now)
        self._recent_misses.append(r.deadline_miss)
        self._add("miss_rate", r.env_step, sum(self._recent_misses) / len(self._recent_misses), now)
        self._add("executed_fraction", r.env_step, r.executed_fraction, now)
        self.total_latency_ms.add(r.latency.total_ms)
        for component in COMPONENTS:
            self.component_sums[component] += latency[component]
        self.decisions += 1

    def episode_end(self, env_step: int, episode_return: float, success: bool) -> None:
        now = time.time()
        self._add("episode_return", env_step, episode_return, now)
        self._add("success", env_step, float(success), now)

    def weights_started(self, env_step: int, version: int, fetched_at: float) -> None:
        """The version fetched on joining (it was not pushed: there is no delivery delay)."""
        self._add("weights_version", env_step, version, fetched_at)

    def weights_applied(self, env_step: int, version: int, delay_ms: float, applied_at: float) -> None:
        self._add("weights_version", env_step, version, applied_at)
        self._add("weights_apply_delay_ms", env_step, delay_ms, applied_at)
        self.weight_apply_ms[version] = delay_ms
        self.weight_applied_at[version] = applied_at

    def flush(self) -> None:
        for path, (steps, values, times) in self._columns.items():
            self.telemetry.columns(path, "env_step", steps, values, times)
        self._columns.clear()

    def component_means(self) -> dict[str, float]:
        """Mean charged latency of each component over every decision, ms."""
        return {c: round(total / max(1, self.decisions), 4) for c, total in self.component_sums.items()}

    def latency_percentiles(self) -> dict[str, float]:
        if not len(self.total_latency_ms):
            return {"p50": 0.0, "p95": 0.0, "p99": 0.0}
        p50, p95, p99 = np.percentile(self.total_latency_ms.values(), [50, 95, 99])
        return {
            "p50": round(float(p50), 4),
            "p95": round(float(p95), 4),
            "p99": round(float(p99), 4),
        }
