"""The phases of ``modec fuzz``: for each key a service listens to, its receiver, the valid message the
hostile payloads are drawn from, how they are sent and what shows that the service still serves."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from modec.errors import ConfigError
from modec.wire.codec import encode
from modec.wire.examples import budget_chunk, budget_request, eval_report
from modec.wire.models import (
    BudgetChunk,
    EvalRequest,
    Weights,
)
from modec.wire.weights import policy_state_bytes
from services.commands.fuzz_harness import (
    Harness,
    Phase,
    Receiver,
    actor_stats,
    learner_stats,
    wait_until,
)
from services.commands.fuzz_settings import (
    ACTOR,
    FUZZ_ACTOR,
    LATER,
    MARK,
    PRIMED,
    REPORT_VERSION,
    SENTINEL_VERSION,
)


def fuzz_phases(h: Harness) -> list[Phase]:
    from hypothesis import strategies as st

    from modec.wire.fuzz import replays, sample_batch

    k, learner, actor, evaluator, ingest = h.keys, h.learner, h.actor, h.evaluator, h.learner.ingest
    started, acting = learner.started_at, policy_state_bytes(learner.learner.network)
    learner.evaluation.pending[REPORT_VERSION, 0] = acting  # a hostile report taken would show in the curve
    primed = [encode(sample_batch(learner.spec, FUZZ_ACTOR, "primed", seq=i)) for i in range(PRIMED)]
    for payload in primed:  # taken now, replayed by the fuzz
        h.net.put(k.transitions(FUZZ_ACTOR), payload)
    if not wait_until(lambda: ingest.batches[FUZZ_ACTOR] == PRIMED, timeout=30):
        raise ConfigError("the learner did not take the valid batches sent before the fuzz")
    on_learner = {"alive": h.running["learner"].alive, "thread": on_thread("learner")}
    on_actor = {"alive": h.running["actor"].alive, "thread": on_thread("actor")}
    up = Receiver("up", lambda: h.progress.rejected, lambda: h.progress_kept, lambda: True, on_main)
    weights = Weights(
        learner_started_at=started + LATER,
        version=0,
        learner_step=0,
        policy=learner.s.policy,
        published_at=time.time(),
        tensors=acting,
    )
    request = EvalRequest(
        learner_started_at=started,
        version=REPORT_VERSION,
        env_steps=0,
        tensors=policy_state_bytes(evaluator.policy.network),
    )
    transitions, stats, budget = k.transitions(FUZZ_ACTOR), k.actor_stats(FUZZ_ACTOR), k.budget(FUZZ_ACTOR)
    stats_kept = lambda: len(set(learner.actors) - {ACTOR, FUZZ_ACTOR})  # noqa: E731 (FUZZ_ACTOR: the sentinel's)
    hostile_weights = lambda: int(actor.weights.order[0] >= started + LATER)  # noqa: E731
    return [
        Phase(
            "transitions",
            transitions,
            "put",
            sample_batch(learner.spec, FUZZ_ACTOR, "hostile", seq=0),
            h._put(transitions),
            [Receiver("learner", lambda: _ingest_drops(ingest), lambda: _fuzz_batches(ingest), **on_learner)],
            extra=replays(primed),
            sentinel=h._sentinel_batch,
        ),
        Phase(
            "actor_stats",
            stats,
            "put",
            actor_stats(FUZZ_ACTOR),
            h._put(stats),
            [Receiver("learner", lambda: learner.stats_rejected, stats_kept, **on_learner), up],
            sentinel=h._sentinel_stats,
        ),
        Phase(
            "learner_stats",
            k.learner_stats(),
            "put",
            learner_stats(MARK),
            h._put(k.learner_stats()),
            [up],
            sentinel=h._sentinel_learner_stats,
        ),
        Phase(
            "eval_report",
            k.eval_report(),
            "put",
            eval_report(started, REPORT_VERSION),
            h._put(k.eval_report()),
            [Receiver("learner", lambda: learner.evaluation.rejected, lambda: _reports(learner), **on_learner)],
            sentinel=h._sentinel_report,
        ),
        Phase(
            "weights_query",
            k.weights(),
            "query",
            weights,
            h._query(k.weights(), Weights),
            [Receiver("learner", None, lambda: 0, answered=lambda: h.answered[k.weights()], **on_learner)],
            extra=st.binary(max_size=256).map(_query_payload),
        ),
        Phase(
            "budget_request",
            budget,
            "query",
            budget_request(FUZZ_ACTOR),
            h._query(budget, BudgetChunk),
            [
                Receiver(
                    "budget",
                    lambda: h.budget.requests_rejected,
                    lambda: h.answered[budget],
                    h.running["budget"].alive,
                    on_callbacks,
                )
            ],
        ),
        Phase(
            "weights",
            k.weights(),
            "put",
            weights,
            h._put(k.weights()),
            [Receiver("actor", lambda: actor.weights.rejected + actor.weights.superseded, hostile_weights, **on_actor)],
            sentinel=h._sentinel_weights,
        ),
        Phase(
            "credits",
            k.credits(ACTOR),
            "put",
            h._credits(MARK),
            h._put(k.credits(ACTOR)),
            [Receiver("actor", lambda: actor.rejected, lambda: int(actor.granted >= MARK), **on_actor)],
            sentinel=h._sentinel_credits,
        ),
        Phase(  # no sentinel: the evaluator runs only the newest request of those waiting
            "eval_request",
            k.eval_request(),
            "put",
            request,
            h._put(k.eval_request()),
            [
                Receiver(
                    "evaluator",
                    lambda: evaluator.rejected + evaluator.superseded,
                    lambda: evaluator.reports,
                    h.running["evaluator"].alive,
                    on_thread("evaluator"),
                )
            ],
        ),
        Phase(  # no sentinel: replies to separate queries come in any order
            "budget_reply",
            h.replies.budget(ACTOR),
            "reply",
            budget_chunk(ACTOR, 0),
            h._send_reply,
            [Receiver("actor", lambda: h.client.rejected, lambda: h.client.received, lambda: True, on_callbacks)],
        ),
    ]


def _fuzz_batches(ingest: Any) -> int:
    """Batches the learner took from anyone but the real actor, the sentinels left out."""
    taken = sum(n for actor_id, n in ingest.batches.items() if actor_id != ACTOR)
    return taken - sum(1 for stream in ingest.received_by_stream if stream.startswith(f"{FUZZ_ACTOR}/sentinel"))


def _reports(learner: Any) -> int:
    """Evaluation reports the learner took, but the sentinels'."""
    return sum(1 for p in learner.evaluation.curve if p["version"] < SENTINEL_VERSION)


def _ingest_drops(ingest: Any) -> int:
    """Batches the learner dropped: malformed, duplicates and out of order."""
    return sum(getattr(ingest, name, 0) for name in ("messages_rejected", "duplicate_batches", "out_of_order"))


def _query_payload(payload: bytes) -> Any:
    from modec.wire.fuzz import Hostile

    return Hostile("random_bytes", f"{len(payload)} random bytes as a query", payload)


def on_callbacks(thread: str) -> bool:
    """Zenoh's callback threads: queryables and replies run there."""
    return not thread.startswith("fuzz-") and thread != "MainThread"


def on_main(thread: str) -> bool:
    return thread == "MainThread"


def on_thread(name: str) -> Callable[[str], bool]:
    return lambda thread: thread == f"fuzz-{name}"
