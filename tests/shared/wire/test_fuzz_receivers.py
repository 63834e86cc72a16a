"""Every receiver against hostile payloads (modec.wire.fuzz), in-process: each one is dropped, never
stored, counted and logged as a warning, and a valid message right after is still taken.

Receivers, as (service, key, message):
  learner    actor/*/transitions       TransitionBatch   LearnerService._take (Ingest)
  learner    actor/*/stats             ActorStats        LearnerService._take_stats
  learner    evaluator/report          EvalReport        LearnerService._evaluations
  learner    learner/weights (query)   any payload       LearnerService._serve_weights
  budget     budget/* (query)          BudgetRequest     BudgetService.handle
  actor      learner/weights           Weights           ActorService._apply_weights (WeightsApplier)
  actor      learner/credits/<id>      Credits           ActorService._read_credits
  actor      learner/weights (reply)   Weights           ActorService._initial_weights
  actor      budget/<id> (reply)       BudgetChunk       BudgetClient (actors and evaluators)
  evaluator  learner/eval_request      EvalRequest       EvaluatorService.run
  up         actor/*/stats, learner/stats  ActorStats, LearnerStats  modec.reporting.progress.FleetProgress

The bugs modec fuzz found are the regression tests at the end.
"""

from __future__ import annotations

import copy
import logging
import os
import re
import threading
import time
import uuid
from pathlib import Path

import pytest
import torch
from conftest import Running, wait_until
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from modec.reporting.progress import FleetProgress
from modec.reporting.telemetry import RecordingTelemetry
from modec.topology import ModularNetConfig
from modec.wire.codec import decode, encode
from modec.wire.examples import actor_stats, budget_chunk, budget_request, eval_report, learner_stats
from modec.wire.fuzz import FAMILIES, Hostile, arrival_orders, hostile, sample_batch
from modec.wire.keys import Keys
from modec.wire.models import (
    BudgetChunk,
    BudgetRequest,
    Credits,
    EvalReport,
    EvalRequest,
    Weights,
)
from modec.wire.transport import MemoryBus, MemoryTransport, Sample, Subscription
from modec.wire.weights import WeightsApplier, policy_state_bytes
from services.actor.evaluator import EvaluatorService, EvaluatorSettings
from services.actor.service import ActorService
from services.actor.settings import ActorSettings
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings

RUN, TASKS, ACTOR = "fuzz", "reach-v3", "orin-0"
NET = ModularNetConfig(hidden=32, routing_hidden=32, head_hidden=(64,))
KEYS = Keys(RUN)
MAX_DEPTH = 20_000
FUZZ = settings(
    max_examples=int(os.environ.get("MODEC_FUZZ_EXAMPLES", "60")),  # more for a long run; modec fuzz sends 10,000
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large],
)
DROP_COUNTER = re.compile(r"reject|duplicat|out_of_order|dropped|stale")


def drops(*receivers: object) -> int:
    """Every drop counter of ``receivers`` (ingest counts duplicates apart from other rejections)."""
    return sum(v for r in receivers for name, v in vars(r).items() if DROP_COUNTER.search(name) and type(v) is int)


def warned(caplog: pytest.LogCaptureFixture, level: int = logging.WARNING) -> bool:
    """A warning (or a line at ``level``) from the project's code, saying what was dropped and why."""
    return any(
        r.levelno >= level and r.name.split(".")[0] in ("modec", "services") and len(r.getMessage()) > 20
        for r in caplog.records
    )


def families(*left_out: str) -> list[str]:
    return [f for f in FAMILIES if f not in left_out]


def common(tmp: Path) -> dict:
    return {"run_id": RUN, "out": tmp, "rerun": False, "tasks": TASKS, "net": NET}


# ---------------------------------------------------------------------------- services, built once


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def learner(folder: Path) -> LearnerService:
    s = LearnerSettings(**common(folder), sac_preset="tiny", resume=False, eval={"every": 0})
    service = LearnerService(s, MemoryTransport(MemoryBus()), RecordingTelemetry())
    service._publish_weights()  # what the weights queryable answers with
    return service


@pytest.fixture(scope="module")
def budget(folder: Path) -> BudgetService:
    return BudgetService(
        BudgetSettings(run_id=RUN, out=folder, rerun=False), MemoryTransport(MemoryBus()), RecordingTelemetry()
    )


@pytest.fixture(scope="module")
def actor_bus() -> MemoryBus:
    return MemoryBus()


@pytest.fixture(scope="module")
def actor(folder: Path, actor_bus: MemoryBus) -> ActorService:
    s = ActorSettings(**common(folder), actor_id=ACTOR, max_episode_steps=20, transition_batch=8)
    return ActorService(s, MemoryTransport(actor_bus), RecordingTelemetry())


def fresh() -> str:
    return uuid.uuid4().hex[:12]


def params(network: torch.nn.Module) -> bytes:
    return policy_state_bytes(network)


# ---------------------------------------------------------------------------- learner


@FUZZ
@given(data=st.data())
def test_learner_drops_hostile_transitions(learner: LearnerService, caplog, data) -> None:
    key = KEYS.transitions(ACTOR)
    base = sample_batch(learner.spec, ACTOR, "hostile", seq=0)
    case: Hostile = data.draw(hostile(base, key, max_depth=MAX_DEPTH), label="case")
    added, dropped = learner.replay.total_added, drops(learner.ingest)
    caplog.clear()
    learner._take(Sample(key, case.payload, time.time()))
    assert learner.replay.total_added == added, f"stored: {case.family} {case.detail}"
    assert drops(learner.ingest) > dropped, f"not counted: {case.family} {case.detail}"
    assert warned(caplog), f"not logged: {case.family} {case.detail}"
    learner._take(Sample(key, encode(sample_batch(learner.spec, ACTOR, fresh(), seq=0)), time.time()))
    assert learner.replay.total_added == added + 4, "a valid batch after the hostile one was not taken"


@FUZZ
@given(order=arrival_orders(5))
def test_replayed_and_out_of_order_batches_are_never_stored_twice(learner: LearnerService, caplog, order) -> None:
    caplog.set_level(logging.INFO)
    key, incarnation = KEYS.transitions(ACTOR), fresh()
    payloads = [encode(sample_batch(learner.spec, ACTOR, incarnation, seq=i)) for i in range(5)]
    stored: list[int] = []
    for seq in order:
        added, dropped = learner.replay.total_added, drops(learner.ingest)
        caplog.clear()
        learner._take(Sample(key, payloads[seq], time.time()))
        if learner.replay.total_added > added:
            assert seq not in stored, f"batch {seq} stored twice (arrivals {order})"
            stored.append(seq)
        else:
            assert drops(learner.ingest) > dropped, f"batch {seq} dropped uncounted (arrivals {order})"
            # resends are routine in the acknowledged protocol: an info line names them
            assert warned(caplog, logging.INFO), f"batch {seq} dropped without a log line (arrivals {order})"
    added = learner.replay.total_added
    learner._take(Sample(key, encode(sample_batch(learner.spec, ACTOR, fresh(), seq=0)), time.time()))
    assert learner.replay.total_added == added + 4


def delivered(key: str, *payloads: bytes) -> Subscription:
    subscription = Subscription()
    for payload in payloads:
        subscription.push(Sample(key, payload, time.time()))
    return subscription


@FUZZ
@given(data=st.data())
def test_learner_drops_hostile_actor_stats(learner: LearnerService, caplog, data) -> None:
    key = KEYS.actor_stats(ACTOR)
    case = data.draw(hostile(actor_stats(ACTOR), key, families(), MAX_DEPTH), label="case")
    before, rejected = dict(learner.actors), learner.stats_rejected
    caplog.clear()
    learner._take_stats(delivered(key, case.payload))
    assert learner.actors == before and all(learner.actors[a] is s for a, s in before.items()), case
    assert learner.stats_rejected == rejected + 1, case
    assert warned(caplog), case
    valid = actor_stats(ACTOR, env_step=learner.stats_rejected)
    learner._take_stats(delivered(key, encode(valid)))
    assert learner.actors[ACTOR] == valid


@FUZZ
@given(data=st.data())
def test_learner_drops_hostile_eval_reports(learner: LearnerService, caplog, data) -> None:
    key = KEYS.eval_report()
    case = data.draw(hostile(eval_report(learner.started_at, 10**6), key, max_depth=MAX_DEPTH), label="case")
    curve, rejected = len(learner.evaluation.curve), learner.evaluation.rejected
    caplog.clear()
    learner._evaluations(delivered(key, case.payload))
    assert len(learner.evaluation.curve) == curve, case
    assert learner.evaluation.rejected == rejected + 1, case
    assert warned(caplog), case
    version = 1000 + curve
    learner.evaluation.pending[version, 0] = params(learner.learner.network)  # asked for at env steps 0
    learner._evaluations(delivered(key, encode(eval_report(learner.started_at, version))))
    assert learner.evaluation.curve[-1]["version"] == version


@FUZZ
@given(data=st.data())
def test_the_weights_queryable_answers_whatever_the_query_holds(learner: LearnerService, data) -> None:
    base = Weights(
        learner_started_at=1.0, version=0, learner_step=0, policy="static", published_at=1.0, tensors=b"x" * 8
    )
    payload = data.draw(st.one_of(st.binary(max_size=64), hostile(base).map(lambda h: h.payload)), label="query")
    reply = learner._serve_weights(KEYS.weights(), payload)
    assert reply is not None and decode(reply, Weights).version == learner.version


# ---------------------------------------------------------------------------- budget service


@FUZZ
@given(data=st.data())
def test_budget_service_drops_hostile_requests(budget: BudgetService, caplog, data) -> None:
    key = KEYS.budget(ACTOR)
    case = data.draw(hostile(budget_request(ACTOR), key, max_depth=MAX_DEPTH), label="case")
    sent, rejected = dict(budget.samples_sent), budget.requests_rejected
    caplog.clear()
    assert budget.handle(key, case.payload) is None, case
    assert dict(budget.samples_sent) == sent, case
    assert budget.requests_rejected == rejected + 1, case
    assert warned(caplog), case
    reply = budget.handle(key, encode(budget_request(ACTOR, start_seq=64)))
    assert reply is not None and decode(reply, BudgetChunk).start_seq == 64


# ---------------------------------------------------------------------------- actor


NEWEST = time.time() + 100  # hostile weights claim a later learner (within the clock skew allowed)


def weights(network: torch.nn.Module, started_at: float, version: int) -> Weights:
    return Weights(
        learner_started_at=started_at,
        version=version,
        learner_step=0,
        policy="static",
        published_at=time.time(),
        tensors=params(network),
    )


@FUZZ
@given(data=st.data())
def test_actor_drops_hostile_weights(actor: ActorService, caplog, data) -> None:
    key = KEYS.weights()
    base = weights(actor.policy.network, NEWEST, 0)
    case = data.draw(hostile(base, key, families(), MAX_DEPTH), label="case")
    order, state, rejected = actor.weights.order, params(actor.policy.network), actor.weights.rejected
    caplog.clear()
    actor._apply_weights(delivered(key, case.payload))
    assert actor.weights.order == order and params(actor.policy.network) == state, case
    assert actor.weights.rejected == rejected + 1, case
    assert warned(caplog), case
    actor._apply_weights(delivered(key, encode(weights(actor.policy.network, 1.0, order[1] + 1))))
    assert actor.policy_version == order[1] + 1


def credits(actor: ActorService, granted: int, actor_id: str = ACTOR) -> Credits:
    return Credits(actor_id=actor_id, incarnation=actor.incarnation, granted_env_steps=granted)


@FUZZ
@given(data=st.data())
def test_actor_drops_hostile_credits(actor: ActorService, caplog, data) -> None:
    key = KEYS.credits(ACTOR)
    case = data.draw(hostile(credits(actor, 10**9), key, families(), MAX_DEPTH), label="case")
    granted, rejected = actor.granted, actor.rejected
    caplog.clear()
    actor._read_credits(delivered(key, case.payload))
    assert actor.granted == granted, case
    assert actor.rejected == rejected + 1, case
    assert warned(caplog), case
    actor._read_credits(delivered(key, encode(credits(actor, granted + 1))))
    assert actor.granted == granted + 1


def test_actor_drops_hostile_initial_weights_replies(actor: ActorService, actor_bus: MemoryBus, caplog) -> None:
    transport = MemoryTransport(actor_bus)
    reply: list[bytes] = [b""]
    valid = encode(weights(actor.policy.network, 1.0, 7))
    hostile_reply = transport.serve(KEYS.weights(), lambda _k, _p: reply[0])  # answers first
    valid_reply = transport.serve(KEYS.weights(), lambda _k, _p: valid)
    base = weights(actor.policy.network, NEWEST, 0)
    # (first weights of another network: a misconfigured run), see the report
    cases = hostile(base, KEYS.weights(), families(), MAX_DEPTH).filter(lambda h: "mismatch" not in h.detail)

    @FUZZ
    @given(case=cases)
    def fuzz(case: Hostile) -> None:
        actor.weights = WeightsApplier(actor.policy.network)  # a fresh actor, before its first weights
        reply[0] = case.payload
        rejected = actor.rejected + actor.weights.rejected
        caplog.clear()
        actor._initial_weights(threading.Event())
        assert actor.policy_version == 7 and actor.weights.applied == 1, case
        assert actor.rejected + actor.weights.rejected == rejected + 1, case
        assert warned(caplog), case

    try:
        fuzz()
    finally:
        hostile_reply.close()
        valid_reply.close()


def test_budget_client_drops_hostile_replies(caplog) -> None:
    from modec.acting.budget_client import BudgetClient

    bus = MemoryBus()
    transport = MemoryTransport(bus)
    reply: list[bytes] = [b""]
    transport.serve(KEYS.budget(ACTOR), lambda _k, _p: reply[0])
    client = BudgetClient(transport, KEYS, ACTOR, "orin", 10.0, default_ms=10.0, request_timeout_s=0.0)

    cases = hostile(budget_chunk(ACTOR, 0), KEYS.budget(ACTOR), families(), MAX_DEPTH)

    @FUZZ
    @given(case=cases)
    def fuzz(case: Hostile) -> None:
        received, rejected = client.received, client.rejected
        reply[0] = case.payload
        caplog.clear()
        client.prefetch()
        assert client.received == received, case
        assert client.rejected == rejected + 1, case
        assert warned(caplog), case
        reply[0] = encode(budget_chunk(ACTOR, received))
        client.prefetch()
        assert client.received == received + 16

    fuzz()


# ---------------------------------------------------------------------------- evaluator


def evaluator_service(folder: Path, budget: BudgetService) -> tuple[EvaluatorService, MemoryTransport]:
    transport = MemoryTransport(MemoryBus())
    transport.serve(KEYS.budget_all(), budget.handle)
    s = EvaluatorSettings(**common(folder), actor_id="evaluator", max_episode_steps=5, eval={"episodes": 1})
    return EvaluatorService(s, transport, RecordingTelemetry()), transport


def eval_request(network: torch.nn.Module, version: int) -> EvalRequest:
    return EvalRequest(learner_started_at=1.0, version=version, env_steps=0, tensors=params(network))


def test_evaluator_drops_hostile_eval_requests(folder: Path, budget: BudgetService, caplog) -> None:
    evaluator, transport = evaluator_service(folder, budget)
    # its simulators first: Hypothesis seeds NumPy's global generator for every example, outside
    # modec.global_rng.LOCK, and Meta-World draws a task's goals from that generator while it builds
    evaluator.env.build_all()
    reports = transport.subscribe(KEYS.eval_report())
    running = Running(evaluator)
    cases = hostile(eval_request(evaluator.policy.network, 5), KEYS.eval_request(), families(), MAX_DEPTH)

    @FUZZ
    @given(case=cases)
    def fuzz(case: Hostile) -> None:
        rejected = evaluator.rejected
        caplog.clear()
        transport.put(KEYS.eval_request(), case.payload)
        assert wait_until(lambda: evaluator.rejected == rejected + 1, timeout=60), case  # polled: within ms here
        assert running.thread.is_alive() and evaluator.reports == 0, case
        assert warned(caplog), case

    try:
        fuzz()
        transport.put(KEYS.eval_request(), encode(eval_request(evaluator.policy.network, 5)))
        report = reports.get(timeout=30)
        assert report is not None and decode(report.payload, EvalReport).version == 5
    finally:
        running.finish()


# ---------------------------------------------------------------------------- modec up's progress line


@FUZZ
@given(data=st.data())
def test_progress_drops_hostile_stats(caplog, data) -> None:
    progress = FleetProgress([ACTOR])
    actor_key, learner_key = KEYS.actor_stats(ACTOR), KEYS.learner_stats()
    left_out = families()
    case = data.draw(
        st.one_of(
            hostile(actor_stats(ACTOR), actor_key, left_out, MAX_DEPTH).map(lambda h: (actor_key, h)),
            hostile(learner_stats(), learner_key, left_out, MAX_DEPTH).map(lambda h: (learner_key, h)),
        ),
        label="case",
    )
    key, h = case
    caplog.clear()
    samples = [Sample(key, h.payload)]
    progress.take(samples if key == actor_key else [], samples if key == learner_key else [])
    assert progress.actors == {} and progress.learner is None, h
    assert warned(caplog), h
    progress.take([Sample(actor_key, encode(actor_stats(ACTOR)))], [Sample(learner_key, encode(learner_stats(3)))])
    assert progress.actors[ACTOR] == actor_stats(ACTOR) and progress.learner == learner_stats(3)


# ---------------------------------------------------------------------------- bugs modec fuzz found (fixed)


def test_actor_refuses_nan_weights(actor: ActorService) -> None:
    network = copy.deepcopy(actor.policy.network)  # the actor's own stays clean for the other tests
    state = {k: v.clone() for k, v in network.state_dict().items()}
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel())
    state[name].view(-1)[0] = float("nan")
    poisoned = Weights(
        learner_started_at=time.time(),  # not from the future: the NaN is what must stop it
        version=0,
        learner_step=0,
        policy="static",
        published_at=time.time(),
        tensors=policy_state_bytes_of(state),
    )
    applier = WeightsApplier(network)
    assert applier.offer([decode(encode(poisoned), Weights)]) is None
    assert applier.rejected == 1
    assert all(torch.isfinite(p).all() for p in network.parameters())


def policy_state_bytes_of(state: dict[str, torch.Tensor]) -> bytes:
    import safetensors.torch

    return safetensors.torch.save({k: v.contiguous() for k, v in state.items()})


def test_evaluator_survives_tensors_that_do_not_load(folder: Path, budget: BudgetService) -> None:
    evaluator, transport = evaluator_service(folder, budget)
    running = Running(evaluator)
    bad = EvalRequest(learner_started_at=1.0, version=1, env_steps=0, tensors=b"\x00" * 64)
    transport.put(KEYS.eval_request(), encode(bad))
    wait_until(lambda: not running.thread.is_alive() or evaluator.rejected > 0, timeout=60)
    alive = running.thread.is_alive()
    running.stop.set()
    running.thread.join(30)
    assert alive and evaluator.rejected == 1


def test_actor_counts_credits_for_another_actor(actor: ActorService, caplog) -> None:
    rejected = actor.rejected
    caplog.clear()
    actor._read_credits(delivered(KEYS.credits(ACTOR), encode(credits(actor, 10**9, actor_id="nano-1"))))
    assert actor.rejected == rejected + 1 and warned(caplog)


def test_learner_logs_stats_for_another_actor(learner: LearnerService, caplog) -> None:
    caplog.clear()
    learner._take_stats(delivered(KEYS.actor_stats(ACTOR), encode(actor_stats("nano-1"))))
    assert warned(caplog)


def test_learner_refuses_nan_success_rate(learner: LearnerService) -> None:
    stats = actor_stats("nan-0").model_copy(update={"success_rate": float("nan")})
    learner._take_stats(delivered(KEYS.actor_stats("nan-0"), encode(stats)))
    assert "nan-0" not in learner.actors


def test_budget_client_counts_chunks_for_another_actor() -> None:
    from modec.acting.budget_client import BudgetClient

    client = BudgetClient(MemoryTransport(MemoryBus()), KEYS, ACTOR, "orin", 10.0, default_ms=10.0)
    client._on_reply(encode(budget_chunk("nano-1", 0)))
    assert client.rejected == 1


@pytest.mark.parametrize(
    ("spec", "request_"),
    [
        ("fixed:0.9x", BudgetRequest(actor_id=ACTOR, device="orin", start_seq=0, count=8, full_latency_ms=1e308)),
        (  # built unchecked, as a hostile peer sends it: the model now refuses such a start_seq
            "trace:{trace}",
            BudgetRequest.model_construct(
                schema_version=1,
                kind="budget_request",
                actor_id=ACTOR,
                device="orin",
                start_seq=2**63,
                count=8,
                full_latency_ms=10.0,
            ),
        ),
    ],
    ids=["relative-spec-huge-latency", "trace-spec-huge-start-seq"],
)
def test_budget_service_counts_requests_it_cannot_answer(tmp_path: Path, spec: str, request_: BudgetRequest) -> None:
    trace = tmp_path / "trace.txt"
    trace.write_text("5\n7\n9\n")
    s = BudgetSettings(run_id=RUN, out=tmp_path, rerun=False, budget_presets={"orin": spec.format(trace=trace)})
    service = BudgetService(s, MemoryTransport(MemoryBus()), RecordingTelemetry())
    assert service.handle(KEYS.budget(ACTOR), encode(request_)) is None
    assert service.requests_rejected == 1


def test_progress_counts_what_it_drops() -> None:
    progress = FleetProgress([ACTOR])
    progress.take(
        [Sample(KEYS.actor_stats(ACTOR), b"\xc1"), Sample(KEYS.actor_stats(ACTOR), encode(actor_stats("x")))], []
    )
    assert "x" not in progress.actors
    assert drops(progress) == 2


@pytest.mark.parametrize("field", ["kind", "schema_version"])
def test_a_field_nested_a_thousand_deep_is_dropped_not_raised(learner: LearnerService, field: str, caplog) -> None:
    """Found by modec fuzz: the codec's error message was a repr of the value (RecursionError)."""
    from modec.wire.fuzz import _nesting
    from modec.wire.fuzz_form import pack_with, wire_form

    payload = pack_with(wire_form(eval_report(learner.started_at, 1)), (field,), _nesting("map", 1010))
    rejected = learner.evaluation.rejected
    learner._evaluations(delivered(KEYS.eval_report(), payload))
    assert learner.evaluation.rejected == rejected + 1 and warned(caplog)
