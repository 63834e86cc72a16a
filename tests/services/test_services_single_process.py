"""The services over the in-memory transport (single-process mode): budget fallback, realtime
pacing, and a learner that resumes from its checkpoint while an actor restarts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import Running, wait_until
from test_end_to_end import NET

from modec.reporting.telemetry import RecordingTelemetry
from modec.wire.transport import MemoryBus, MemoryTransport
from services.actor.service import ActorService
from services.actor.settings import ActorSettings
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings

TASKS = "reach-v3,button-press-v3"


def orin_full_ms() -> float:
    """What Orin charges for NET's full network (the charge follows the network that runs)."""
    from modec.emulation.devices import get_profile
    from modec.emulation.twins import full_network_units, modular_base_units

    return get_profile("orin").nominal_ms(full_network_units(NET), modular_base_units(NET, 2, 4))


def settings(tmp_path: Path) -> dict:
    return {"run_id": "mem", "out": tmp_path, "seed": 1, "rerun": False}


def learner(tmp_path: Path, bus: MemoryBus) -> LearnerService:
    s = LearnerSettings(**settings(tmp_path), tasks=TASKS, sac_preset="tiny", net=NET, credit_chunk=32)
    return LearnerService(s, MemoryTransport(bus), RecordingTelemetry())


def actor(tmp_path: Path, bus: MemoryBus, steps: int, **extra) -> tuple[ActorService, RecordingTelemetry]:
    telemetry = RecordingTelemetry()
    s = ActorSettings(
        **settings(tmp_path),
        actor_id="orin-0",
        device="orin",
        tasks=TASKS,
        steps=steps,
        max_episode_steps=50,
        transition_batch=8,
        net=NET,
        **extra,
    )
    return ActorService(s, MemoryTransport(bus), telemetry), telemetry


def run_actor(service: ActorService) -> dict:
    running = Running(service)
    running.thread.join(120)
    assert not running.thread.is_alive()
    return running.finish()


def test_actor_without_budget_service_uses_its_default_and_counts_the_steps(tmp_path: Path) -> None:
    bus = MemoryBus()
    running_learner = Running(learner(tmp_path, bus))
    default = round(0.9 * orin_full_ms(), 3)
    service, telemetry = actor(tmp_path, bus, steps=40, default_constraint_ms=default)
    summary = run_actor(service)
    running_learner.finish()
    assert summary["budget_default_steps"] == 40
    assert summary["budget_samples_received"] == 0
    constraints = [v for _, v in telemetry.series["actor/orin-0/latency/constraint_ms"]]
    assert constraints == pytest.approx([default] * 40)
    # 10% below the full network's charge: nearly every step misses
    assert summary["deadline_misses"] >= 35


def test_an_actor_follows_the_budget_service_again_once_it_is_back(tmp_path: Path) -> None:
    bus = MemoryBus()
    running_learner = Running(learner(tmp_path, bus))
    default = 123.0  # far from every Orin preset: the steps that used it are plain to see
    service, telemetry = actor(tmp_path, bus, steps=1000, default_constraint_ms=default)
    running_actor = Running(service)
    assert wait_until(lambda: service.budget.default_steps >= 20, timeout=60)  # the budget service is down
    budget = Running(BudgetService(BudgetSettings(**settings(tmp_path)), MemoryTransport(bus), RecordingTelemetry()))
    running_actor.thread.join(120)  # it finishes its steps by itself
    summary = running_actor.finish()
    running_learner.finish()
    budget.finish()
    constraints = [v for _, v in telemetry.series["actor/orin-0/latency/constraint_ms"]]
    defaults = summary["budget_default_steps"]
    assert 20 <= defaults < 1000 and summary["budget_samples_received"] > 0
    # the default while it was down, the service's samples (Orin's 10 to 14 ms presets) after
    assert constraints[:defaults] == pytest.approx([default] * defaults)
    assert all(8 <= c <= 20 for c in constraints[defaults:]) and len(constraints) == 1000


def test_realtime_paces_the_actor_to_its_emulated_clock(tmp_path: Path) -> None:
    bus = MemoryBus()
    running_budget = Running(
        BudgetService(BudgetSettings(**settings(tmp_path)), MemoryTransport(bus), RecordingTelemetry())
    )
    running_learner = Running(learner(tmp_path, bus))
    service, telemetry = actor(tmp_path, bus, steps=60, realtime=True)
    summary = run_actor(service)
    running_learner.finish()
    running_budget.finish()
    constraints = [v for _, v in telemetry.series["actor/orin-0/latency/constraint_ms"]]
    assert summary["budget_default_steps"] == 0
    # one control period (the step's constraint) per step: at least their sum of wall time
    assert summary["stepping_s"] >= 0.98 * sum(constraints) / 1e3


def test_learner_resumes_and_a_restarted_actor_is_a_new_stream(tmp_path: Path) -> None:
    bus = MemoryBus()
    first = learner(tmp_path, bus)
    running = Running(first)
    summary_1 = run_actor(actor(tmp_path, bus, steps=120)[0])
    assert wait_until(lambda: first.ingest.total == 120 and first.updates >= 60, timeout=60)
    learner_1 = running.finish()
    assert learner_1["transitions_received"] == 120

    bus = MemoryBus()  # a fresh network: both processes restart
    second = learner(tmp_path, bus)
    assert second.resumed_from == learner_1["updates"]
    assert len(second.replay) == 120
    assert second.version == learner_1["final_policy_version"] + 1  # versions only ever increase
    running = Running(second)
    summary_2 = run_actor(actor(tmp_path, bus, steps=80)[0])
    assert wait_until(lambda: second.ingest.total == 200, timeout=60)
    learner_2 = running.finish()
    # the restarted actor numbers its batches from 0 again: nothing is taken for a duplicate
    assert learner_2["transitions_rejected"] == 0
    assert learner_2["transitions_received_by_actor"] == {"orin-0": 200}
    assert summary_2["final_policy_version"] > learner_1["final_policy_version"]
    assert learner_2["resumed_from_updates"] == learner_1["updates"]
    assert len(second.replay) == 200
    assert summary_1["transitions_sent"] + summary_2["transitions_sent"] == 200


def test_bad_transition_message_is_counted_and_dropped(tmp_path: Path) -> None:
    bus = MemoryBus()
    service = learner(tmp_path, bus)
    running = Running(service)
    transport = MemoryTransport(bus)
    transport.put("modec/mem/actor/orin-0/transitions", b"\x93garbage")
    transport.put("modec/mem/actor/orin-0/transitions", b"\xff" * (17 * 1024 * 1024))
    assert wait_until(lambda: service.ingest.rejected == 2, timeout=10)
    summary = run_actor(actor(tmp_path, bus, steps=30)[0])
    assert wait_until(lambda: service.ingest.total == 30, timeout=30)
    result = running.finish()
    assert result["transitions_rejected"] == 2
    assert result["transitions_received"] == summary["transitions_sent"] == 30


def test_single_step_actor_still_reports(tmp_path: Path) -> None:
    bus = MemoryBus()
    running = Running(learner(tmp_path, bus))
    summary = run_actor(actor(tmp_path, bus, steps=1)[0])
    running.finish()
    assert summary["env_steps"] == summary["transitions_sent"] == 1


def test_actor_with_another_network_than_the_learner_stops_with_a_message(tmp_path: Path) -> None:
    from modec.errors import ConfigError
    from modec.topology import ModularNetConfig

    bus = MemoryBus()
    running = Running(learner(tmp_path, bus))
    telemetry = RecordingTelemetry()
    s = ActorSettings(
        **settings(tmp_path),
        actor_id="orin-0",
        device="orin",
        tasks=TASKS,
        steps=10,
        net=ModularNetConfig(hidden=48, routing_hidden=32, head_hidden=(64,)),
    )
    service = ActorService(s, MemoryTransport(bus), telemetry)
    import threading

    with pytest.raises(ConfigError, match="same --tasks, --policy and --net"):
        service.run(threading.Event())
    running.finish()


def test_learner_refuses_a_checkpoint_made_with_other_settings(tmp_path: Path) -> None:
    from modec.errors import ConfigError

    bus = MemoryBus()
    first = learner(tmp_path, bus)
    running = Running(first)
    run_actor(actor(tmp_path, bus, steps=20)[0])
    running.finish()
    other = LearnerSettings(**settings(tmp_path), tasks="reach-v3", sac_preset="tiny", net=NET)
    with pytest.raises(ConfigError, match="obs_dim"):
        LearnerService(other, MemoryTransport(MemoryBus()), RecordingTelemetry())


def test_actor_applies_only_newer_weights_and_a_restarted_learner_outranks(tmp_path: Path) -> None:
    from modec.wire.codec import encode
    from modec.wire.models import Weights
    from modec.wire.weights import policy_state_bytes

    bus = MemoryBus()
    service, _ = actor(tmp_path, bus, steps=1)
    sub = service.transport.subscribe(service.keys.weights())
    tensors = policy_state_bytes(service.policy.network)

    def push(started_at: float, version: int) -> None:
        w = Weights(
            learner_started_at=started_at,
            version=version,
            learner_step=0,
            policy="static",
            published_at=0.0,
            tensors=tensors,
        )
        service.transport.put(service.keys.weights(), encode(w))

    push(100.0, 5)
    service._apply_weights(sub)
    assert (service.weights.order, service.policy_version) == ((100.0, 5), 5)
    push(100.0, 3)  # older version of the same learner
    push(50.0, 12)  # a late message from a learner that was replaced
    service._apply_weights(sub)
    assert service.policy_version == 5
    push(200.0, 0)  # a restarted learner starts again at 0 and wins
    service._apply_weights(sub)
    assert (service.weights.order, service.policy_version) == ((200.0, 0), 0)
    service.transport.put(service.keys.weights(), b"\x00garbage")
    service._apply_weights(sub)
    assert service.weights.rejected == 1 and service.policy_version == 0
    service.env.close()


def test_broken_first_weights_are_dropped_not_fatal(tmp_path: Path) -> None:
    from modec.wire.codec import encode
    from modec.wire.models import Weights

    bus = MemoryBus()
    service, _ = actor(tmp_path, bus, steps=1)
    broken = Weights(
        learner_started_at=1.0,
        version=0,
        learner_step=0,
        policy="static",
        published_at=0.0,
        tensors=b"not safetensors at all",
    )
    service.transport.serve(service.keys.weights(), lambda _k, _p: encode(broken))
    assert not service.weights.load(broken, first=True)  # counted and dropped: a later reply may be fine
    assert service.weights.rejected == 1 and service.policy_version == -1
    service.env.close()


def test_learner_clamps_a_wild_progress_report(tmp_path: Path) -> None:
    from modec.wire import examples
    from modec.wire.codec import decode, encode
    from modec.wire.models import Credits

    bus = MemoryBus()
    service = learner(tmp_path, bus)
    transport = MemoryTransport(bus)
    stats_sub = service.transport.subscribe(service.keys.actor_stats_all())
    credits_sub = transport.subscribe(service.keys.credits("orin-0"))
    for env_step in (0, 2**52):  # the second report claims far more steps than were granted
        stats = examples.actor_stats("orin-0", env_step, incarnation="i1", target_env_steps=10, success_rate=0.0)
        transport.put(service.keys.actor_stats("orin-0"), encode(stats))
        service._take_stats(stats_sub)
        service._grant()
    grants = [decode(s.payload, Credits).granted_env_steps for s in credits_sub.drain()]
    assert grants and max(grants) <= 2 * service.s.credit_chunk


def test_a_trace_is_replayed_per_episode_and_a_fixed_spec_every_step(tmp_path: Path) -> None:
    trace = tmp_path / "trace.txt"
    short, long = round(0.5 * orin_full_ms(), 3), round(3 * orin_full_ms(), 3)
    trace.write_text(f"# recorded constraints, ms\n{short}\n{long}\n")
    bus = MemoryBus()
    budget = BudgetSettings(
        **settings(tmp_path),
        budget_presets={"orin-0": f"trace:{trace}", "xavier": "fixed:0.95x"},
        resample_by={"orin-0": "episode"},
    )
    running_budget = Running(BudgetService(budget, MemoryTransport(bus), RecordingTelemetry()))
    running_learner = Running(learner(tmp_path, bus))
    orin, orin_telemetry = actor(tmp_path, bus, steps=150)  # three 50-step episodes
    orin_summary = run_actor(orin)
    xavier = ActorSettings(
        **settings(tmp_path), actor_id="xavier-1", device="xavier", tasks=TASKS, steps=20, transition_batch=8, net=NET
    )
    xavier_telemetry = RecordingTelemetry()
    xavier_summary = run_actor(ActorService(xavier, MemoryTransport(bus), xavier_telemetry))
    running_learner.finish()
    budget_summary = running_budget.finish()
    constraints = [v for _, v in orin_telemetry.series["actor/orin-0/latency/constraint_ms"]]
    assert constraints == pytest.approx([short] * 50 + [long] * 50 + [short] * 50)  # a line per episode, looping
    assert orin_summary["budget_default_steps"] == 0 and orin_summary["budget_preset"] == f"trace:{trace}"
    # Orin's full network misses every step at half its charge and meets every one at three times it
    assert orin_summary["deadline_misses"] == 100
    xavier_full = 1.5 * orin_full_ms()
    xavier_constraints = [v for _, v in xavier_telemetry.series["actor/xavier-1/latency/constraint_ms"]]
    assert xavier_constraints == pytest.approx([0.95 * xavier_full] * 20, rel=1e-6)
    # a miss is a step whose charged latency exceeded its constraint
    totals = [v for _, v in xavier_telemetry.series["actor/xavier-1/latency/total_ms"]]
    assert xavier_summary["deadline_misses"] == sum(t > 0.95 * xavier_full for t in totals) >= 12
    assert budget_summary["presets"] == {"orin-0": f"trace:{trace}", "xavier-1": "fixed:0.95x"}


def test_an_actor_killed_before_its_first_batch_lost_nothing(tmp_path: Path) -> None:
    """The chaos run's case, without processes: an actor's first process writes its part when it
    starts and is killed before its first batch (here: it waits for weights no learner sends, and
    its part is left as a SIGKILL leaves it); its restart sends everything. The learner has no stream
    of the first: the accounting holds 0 of it, and nothing is lost."""
    from modec.files import write_json_atomic
    from modec.reporting import summary as run_summary
    from modec.runtime import PartFile, part_path
    from services.commands.summarize import SummarizeSettings, run_summarize

    first, _ = actor(tmp_path, MemoryBus(), steps=40)  # a network without a learner: no weights come
    first.part = PartFile(part_path(first.s, "actor", first.s.actor_id))
    running_first = Running(first)
    assert wait_until(lambda: first.part.path.exists(), timeout=60)
    killed = json.loads(first.part.path.read_text())  # the part a SIGKILL leaves: the first one's, running
    running_first.finish()
    write_json_atomic(first.part.path, killed)

    bus = MemoryBus()
    running_learner = Running(learner(tmp_path, bus))
    second, _ = actor(tmp_path, bus, steps=40, restart=1)
    second_summary = run_actor(second)
    write_json_atomic(part_path(second.s, "actor", second.s.actor_id), second_summary)
    learner_summary = running_learner.finish()
    write_json_atomic(tmp_path / "parts" / "learner-main.json", learner_summary)

    assert killed["running"] and killed["transitions_sent"] == killed["transitions_acked"] == 0
    by_stream = learner_summary["transitions_received_by_stream"]
    assert by_stream == {f"orin-0/{second.incarnation}": 40}  # no stream of the first process
    summary = run_summary.collect(tmp_path, "mem")
    assert [a["incarnation"] for a in summary["actors"]] == [first.incarnation, second.incarnation]
    assert summary["transitions_lost"] == 0 and summary["transitions_unacked"] == 0
    assert summary["streams"] == [
        {"stream": f"orin-0/{first.incarnation}", "sent": 0, "acked": 0, "held": 0, "offline_dropped": 0, "lost": 0},
        {"stream": f"orin-0/{second.incarnation}", "sent": 40, "acked": 40, "held": 40, "offline_dropped": 0,
         "lost": 0},
    ]  # fmt: skip
    # modec summarize, the same accounting from the same parts
    assert run_summarize(SummarizeSettings(out=tmp_path, run_id="mem")) == 0
    written = json.loads((tmp_path / "summary.json").read_text())
    assert written["streams"] == summary["streams"] and written["transitions_lost"] == 0
    assert "| orin-0 (killed) | orin | 0 | 0 |" in (tmp_path / "summary.md").read_text()
