"""Per-step actor metrics, buffered and sent to telemetry as columns."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from modec.rollout import StepRecord
from modec.telemetry import Telemetry, entity


class ActorMetrics:
    """Collects per-step figures for Rerun and keeps the latencies for the summary."""

    def __init__(self, telemetry: Telemetry, actor_id: str) -> None:
        self.telemetry, self.actor_id = telemetry, actor_id
        self._columns: dict[str, tuple[list[int], list[float]]] = defaultdict(lambda: ([], []))
        self.total_latency_ms: list[float] = []
        self.weight_apply_ms: dict[int, float] = {}  # pushed version -> publish-to-apply delay
        self.weight_applied_at: dict[int, float] = {}  # pushed version -> unix time applied

    def _add(self, group: str, metric: str, step: int, value: float) -> None:
        steps, values = self._columns[entity("actor", self.actor_id, group, metric)]
        steps.append(step)
        values.append(value)

    def record(self, r: StepRecord) -> None:
        for component, value in r.latency.as_dict().items():
            self._add("latency", f"{component}_ms", r.env_step, value)
        self._add("budget", "constraint_ms", r.env_step, r.constraint_ms)
        self._add("budget", "deadline_miss", r.env_step, float(r.deadline_miss))
        self._add("budget", "executed_fraction", r.env_step, r.executed_fraction)
        self.total_latency_ms.append(r.latency.total_ms)

    def episode_end(self, env_step: int, episode_return: float, success: bool) -> None:
        self._add("episode", "return", env_step, episode_return)
        self._add("episode", "success", env_step, float(success))

    def weights_applied(self, env_step: int, version: int, delay_ms: float, applied_at: float) -> None:
        self._add("weights", "policy_version", env_step, version)
        self._add("weights", "apply_delay_ms", env_step, delay_ms)
        self.weight_apply_ms[version] = delay_ms
        self.weight_applied_at[version] = applied_at

    def flush(self) -> None:
        for path, (steps, values) in self._columns.items():
            self.telemetry.columns(path, "env_step", steps, values)
        self._columns.clear()

    def latency_percentiles(self) -> dict[str, float]:
        if not self.total_latency_ms:
            return {"p50": 0.0, "p95": 0.0, "p99": 0.0}
        p50, p95, p99 = np.percentile(np.asarray(self.total_latency_ms), [50, 95, 99])
        return {
            "p50": round(float(p50), 4),
            "p95": round(float(p95), 4),
            "p99": round(float(p99), 4),
        }
