"""Valid example messages: what modec fuzz mutates, and what its checks send right after a hostile
payload to see that a receiver still serves. No hypothesis here: ``modec fuzz`` imports it at start."""

from __future__ import annotations

from typing import Any

import numpy as np

from modec.wire.models import ActorStats, BudgetChunk, BudgetRequest, EvalReport, LearnerStats


def actor_stats(actor_id: str, env_step: int = 0, **fields: Any) -> ActorStats:
    values = {
        "incarnation": "fuzz",
        "device": "orin",
        "target_env_steps": 100,
        "episodes": 0,
        "transitions_sent": 0,
        "deadline_misses": 0,
        "budget_default_steps": 0,
        "policy_version": 0,
        "success_rate": 0.5,
    }
    return ActorStats(actor_id=actor_id, env_step=env_step, **{**values, **fields})


def learner_stats(learner_step: int = 0, **fields: Any) -> LearnerStats:
    values = {
        "transitions_received": 0,
        "transitions_received_session": 0,
        "transitions_rejected": 0,
        "updates": 0,
        "updates_due": 0,
        "policy_version": 0,
        "updates_per_s": 1.0,
    }
    return LearnerStats(learner_step=learner_step, **{**values, **fields})


def eval_report(learner_started_at: float, version: int) -> EvalReport:
    return EvalReport(
        learner_started_at=learner_started_at,
        version=version,
        env_steps=0,
        episodes=1,
        success_rate=0.0,
        mean_return=0.0,
        miss_rate=0.0,
    )


def budget_request(actor_id: str, start_seq: int = 0) -> BudgetRequest:
    return BudgetRequest(actor_id=actor_id, device="orin", start_seq=start_seq, count=64, full_latency_ms=10.0)


def budget_chunk(actor_id: str, start_seq: int) -> BudgetChunk:
    constraints = np.full(16, 12.0, dtype=np.float32)
    return BudgetChunk(
        actor_id=actor_id, preset="orin-12-2", resample="step", start_seq=start_seq, constraints_ms=constraints
    )
