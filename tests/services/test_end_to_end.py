"""Budget + learner + two actors in one pytest process, over real Zenoh peers and real Meta-World."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import Running, wait_until

from modec.emulation.budget import ConstraintStream, get_preset
from modec.reporting.telemetry import RecordingTelemetry
from modec.topology import ModularNetConfig
from services.actor.service import ActorService
from services.actor.settings import ActorSettings
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings

TASKS = "reach-v3,button-press-v3"
NET = ModularNetConfig(hidden=32, routing_hidden=32, head_hidden=(64,))
STEPS = 300
POLICY_GROUPS = {"modec", "dsnet", "d2nn", "drnet", "rlaa"}  # each policy's own settings (not the budget's)


def make_fleet(zenoh_mesh, tmp_path: Path, steps: int = STEPS, **policy):
    budget_t, learner_t, actor_a_t, actor_b_t = zenoh_mesh(4)
    common = {"run_id": "e2e", "out": tmp_path, "seed": 3, "rerun": False, **policy}
    budget = BudgetService(
        BudgetSettings(**{k: v for k, v in common.items() if k not in POLICY_GROUPS}), budget_t, RecordingTelemetry()
    )
    learner_settings = LearnerSettings(**common, tasks=TASKS, sac_preset="tiny", net=NET, credit_chunk=64)
    learner = LearnerService(learner_settings, learner_t, RecordingTelemetry())
    actors, telemetry = [], {}
    for index, (device, transport) in enumerate([("orin", actor_a_t), ("nano", actor_b_t)]):
        actor_id = f"{device}-{index}"
        telemetry[actor_id] = RecordingTelemetry()
        settings = ActorSettings(
            **common,
            actor_id=actor_id,
            device=device,
            tasks=TASKS,
            actor_index=index,
            n_actors=2,
            steps=steps,
            max_episode_steps=100,
            transition_batch=16,
            net=NET,
            weights_timeout_s=30,
        )
        actors.append(ActorService(settings, transport, telemetry[actor_id]))
    return budget, learner, actors, telemetry


@pytest.fixture
def fleet(zenoh_mesh, tmp_path: Path):
    return make_fleet(zenoh_mesh, tmp_path)


def run_fleet(budget, learner, actors) -> tuple[list[dict], dict, dict]:
    running_budget, running_learner = Running(budget), Running(learner)
    running_actors = [Running(a) for a in actors]
    for r in running_actors:
        r.thread.join(240)
        assert not r.thread.is_alive(), "actor did not finish its steps"
    summaries = [r.finish() for r in running_actors]
    sent = sum(s["transitions_sent"] for s in summaries)
    assert wait_until(lambda: learner.ingest.total >= sent, timeout=30)
    assert wait_until(lambda: learner.updates >= learner._updates_due(), timeout=60)
    return summaries, running_learner.finish(), running_budget.finish()


def test_modec_trains_end_to_end_adapters_selector_and_distillation(zenoh_mesh, tmp_path: Path) -> None:
    modec = {"adapter_samples": 100, "adapter_epochs": 20, "distill_start": 64, "selector_batch": 64,
             "selector_ratio": 0.05, "distill_ratio": 0.05, "distill_batch": 16}  # fmt: skip
    budget, learner, actors, telemetry = make_fleet(zenoh_mesh, tmp_path, steps=400, policy="modec", modec=modec)
    summaries, learner_summary, _ = run_fleet(budget, learner, actors)
    assert learner_summary["transitions_received"] == 800 and learner_summary["transitions_rejected"] == 0
    updates = learner_summary["updates_by_schedule"]
    assert updates["base"] > 0 and updates["selector"] > 0 and updates["distill"] > 0
    # each device's adapter was fitted from that device's own samples
    assert set(learner_summary["adapters"]) == {"orin", "nano"}
    assert all(a["samples"] == 100 and a["fits"] == 1 for a in learner_summary["adapters"].values())
    for actor_id, summary in zip(["orin-0", "nano-1"], summaries, strict=True):
        series = telemetry[actor_id].series
        # selection and adapter are charged now
        assert min(v for _, v in series[f"actor/{actor_id}/components/selection_ms"]) > 0
        assert min(v for _, v in series[f"actor/{actor_id}/components/adapter_ms"]) > 0
        # once the adapter is fitted, budgets follow the constraint and deadlines are met
        misses = {int(t["env_step"]) for t, _ in series[f"actor/{actor_id}/latency/deadline_miss"]}
        late = [step for step in range(250, 400)]
        assert sum(step in misses for step in late) <= 0.1 * len(late), summary["deadline_miss_rate"]
        assert summary["weight_versions_applied"] >= 3


def test_a_learner_whose_fit_is_slow_still_grants_credits_and_answers_stats(zenoh_mesh, tmp_path: Path) -> None:
    """Issue 24: the adapter fit runs in slices between the learner's updates. Here the first fit
    does not end until the test lets it (each of its slices sleeps 20 ms): meanwhile both actors
    take every one of their steps, which needs credit after credit, and the learner keeps
    publishing its stats."""
    import threading
    import time

    from modec.wire.keys import Keys

    modec = {"adapter_samples": 100, "adapter_epochs": 5}
    budget, learner, actors, _ = make_fleet(zenoh_mesh, tmp_path, steps=300, policy="modec", modec=modec)
    fitter = learner.learner.fitter
    real_fit, release, started = fitter.fit, threading.Event(), []

    def slow_fit(device, samples, model):
        started.append(device)
        slices = 0
        while not release.is_set() and slices < 15000:  # at most 5 minutes
            time.sleep(0.02)
            slices += 1
            yield min(0.99, slices / 15000)
        return (yield from real_fit(device, samples, model))

    fitter.fit = slow_fit
    watcher = learner.transport.subscribe(Keys("e2e").learner_stats())  # its own puts reach it too
    running_budget, running_learner = Running(budget), Running(learner)
    running_actors = [Running(a) for a in actors]
    assert wait_until(lambda: bool(started), timeout=120), "no adapter fit started"
    watcher.drain()  # what came before the fit
    for r in running_actors:
        r.thread.join(240)
        assert not r.thread.is_alive(), "an actor did not finish its steps while the fit ran"
    # every step was granted, and the fit had not ended: the loop served beside it
    assert fitter.job is not None and fitter.job.result is None and started == [fitter.job.device]
    assert learner.ingest.total == 600
    assert "fitting" in learner.phase()
    stats_during_fit = len(watcher.drain())
    assert stats_during_fit >= 2  # one a second (stats_every_s)
    version = learner.version
    release.set()
    assert wait_until(lambda: set(fitter.log) == {"orin", "nano"}, timeout=120), fitter.log
    assert learner.version > version  # an applied fit is published with the weights
    summaries = [r.finish() for r in running_actors]
    learner_summary, _ = running_learner.finish(), running_budget.finish()
    assert all(s["env_steps"] == 300 for s in summaries)
    assert learner_summary["duplicates_dropped"] == 0  # nothing was resent: the learner never went quiet
    assert learner_summary["serving"]["fitting"] is None and learner_summary["adapters"]["orin"]["fits"] == 1


def test_fleet_trains_end_to_end(fleet) -> None:
    budget, learner, actors, telemetry = fleet
    # run_fleet waits until the learner has done the updates the replay ratio asks for
    summaries, learner_summary, budget_summary = run_fleet(budget, learner, actors)
    sent = sum(s["transitions_sent"] for s in summaries)

    # the learner received exactly the transitions sent, actor by actor, none rejected or missing
    assert sent == 2 * STEPS
    assert learner_summary["transitions_received"] == sent
    assert learner_summary["transitions_received_by_actor"] == {s["actor_id"]: s["transitions_sent"] for s in summaries}
    assert learner_summary["transitions_rejected"] == 0
    assert learner_summary["batches_missing"] == 0
    # flow control held the replay ratio (tiny preset: 0.5 updates per step)
    assert learner_summary["updates"] == pytest.approx(0.5 * sent, abs=2)

    for s in summaries:
        assert s["env_steps"] == STEPS
        # actors applied new weight versions published by the learner
        assert s["weight_versions_applied"] >= 3
        assert s["final_policy_version"] > 0
        assert s["final_policy_version"] <= learner_summary["final_policy_version"]

    # constraints reached the actors: the constraints they logged are the budget service's stream
    for actor_id, s in zip(["orin-0", "nano-1"], summaries, strict=True):
        assert s["budget_default_steps"] == 0
        preset = budget_summary["presets"][actor_id]
        expected = ConstraintStream(get_preset(preset), seed=3, actor_id=actor_id).take(0, STEPS, 1.0)
        logged = [v for _, v in telemetry[actor_id].series[f"actor/{actor_id}/latency/constraint_ms"]]
        np.testing.assert_allclose(logged, expected, rtol=1e-6)
    assert budget_summary["samples_sent"] >= 2 * STEPS
    assert budget_summary["presets"] == {"orin-0": "orin-12-2", "nano-1": "nano-36-8"}

    # every component of the latency breakdown and the episode curves were logged per step
    for actor_id in ("orin-0", "nano-1"):
        series = telemetry[actor_id].series
        for component in ("encoder", "selection", "adapter", "base"):
            assert len(series[f"actor/{actor_id}/components/{component}_ms"]) == STEPS
        # the stack's top is the total, drawn with the constraint and the misses
        totals = [v for _, v in series[f"actor/{actor_id}/latency/total_ms"]]
        assert len(totals) == STEPS
        misses = series[f"actor/{actor_id}/latency/deadline_miss"]
        constraints = [v for _, v in series[f"actor/{actor_id}/latency/constraint_ms"]]
        assert len(misses) == sum(t > c for t, c in zip(totals, constraints, strict=True))
        assert telemetry[actor_id].styles[f"actor/{actor_id}/latency/total_ms"].name == "+ base = total (ms)"
        assert len(series[f"actor/{actor_id}/episode/return"]) == STEPS // 100
    # the learner's transitions carry lag information and it was measured
    assert learner_summary["policy_lag"]["max"] >= 0
    assert (Path(learner.checkpoint_dir) / "checkpoint.json").exists()
