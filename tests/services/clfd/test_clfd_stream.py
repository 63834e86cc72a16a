"""modec clfd stream's services over real in-process Zenoh peers and real Meta-World: the learner learns two
tasks streamed by a demonstrator, in order, keeps the first, and publishes increasing versions; the driver's
field is charged by the device and judged against the budget service's constraints like any policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from conftest import Running, wait_until

from modec.clfd import checkpoint as clfd_checkpoint
from modec.clfd.demos import DemoConfig, record_demonstrations
from modec.clfd.stream import ContinualGenerator, GeneratorPolicy, load_generator
from modec.emulation.devices import get_profile
from modec.reporting.telemetry import RecordingTelemetry
from modec.sources import load, to_argv
from modec.wire.codec import decode, encode
from modec.wire.keys import Keys
from modec.wire.models import GeneratorWeights
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings
from services.clfd.demonstrator import ClfdDemonstratorService
from services.clfd.driver import ClfdDriverService
from services.clfd.learner import ClfdLearnerService
from services.clfd.runtime import LEARNER
from services.clfd.settings import (
    ClfdDemonstratorSettings,
    ClfdDriverSettings,
    ClfdLearnerSettings,
    ClfdNetSettings,
    DemoSettings,
)
from services.cli import COMMANDS
from services.commands.clfd_stream import ClfdStreamSettings, plan

torch.set_num_threads(1)

RUN = "clfd-test"
TASKS = "reach-v3,reach-wall-v3"
NET = ClfdNetSettings(
    task_emb_dim=4, hypernet_hidden=[32], target_hidden=[16], lyapunov_hidden=[16], iterations=80, lr=5e-3
)
DEMO = DemoSettings(points=20)
KEEP_FACTOR = 2.0  # the first task's DTW after the second may grow at most this much (measured here: 1.35)
WAIT_S = 300.0  # for what must come (it does within seconds here): generous for a slow, busy machine


def test_learner_learns_streamed_tasks_in_order_keeps_the_first_and_publishes_versions(
    tmp_path: Path, zenoh_mesh
) -> None:
    learner_t, demonstrator_t, watcher = zenoh_mesh(3)
    keys = Keys(RUN)
    published = watcher.subscribe(keys.generator_weights())
    demos_seen = watcher.subscribe(keys.demonstrations_all())
    learner = ClfdLearnerService(
        ClfdLearnerSettings(run_id=RUN, out=tmp_path, rerun=False, demos_per_task=3, demo=DEMO, net=NET),
        learner_t,
        RecordingTelemetry(),
    )
    running_learner = Running(learner)
    assert wait_until(lambda: watcher.alive(keys.alive(LEARNER, "main"), timeout=0.2), timeout=WAIT_S)
    watcher.put(keys.demonstrations("demo-0"), b"\xc1 not msgpack")  # a bad message: counted, dropped
    demonstrator = ClfdDemonstratorService(
        ClfdDemonstratorSettings(run_id=RUN, out=tmp_path, rerun=False, tasks=TASKS, demos_per_task=3, demo=DEMO),
        demonstrator_t,
        RecordingTelemetry(),
    )
    running_demonstrator = Running(demonstrator)
    first = demos_seen.get(timeout=WAIT_S)  # the watcher's own bad message comes back to it first
    while first is not None and first.payload.startswith(b"\xc1"):
        first = demos_seen.get(timeout=WAIT_S)
    assert first is not None
    watcher.put(first.key, first.payload)  # the same demonstration again: a duplicate
    assert wait_until(lambda: len(learner.generator.prepared) == 2, timeout=WAIT_S)
    versions = [decode(s.payload, GeneratorWeights) for s in _wait_for(published, 2)]
    running_demonstrator.finish()
    summary = running_learner.finish()

    assert [v.version for v in versions] == [1, 2]
    assert [[t.name for t in v.tasks] for v in versions] == [["reach-v3"], ["reach-v3", "reach-wall-v3"]]
    assert summary["tasks"] == ["reach-v3", "reach-wall-v3"]  # in the order they arrived
    assert summary["demonstrations"] == {"received": 6, "rejected": 1, "duplicates": 1, "late": 0}
    (before,), (after, second) = summary["dtw_mean"][0][:1], summary["dtw_mean"][1]
    spread = summary["demonstration_spread"]
    assert before < spread[0] and second < spread[1]  # each learned better than the demonstrations' mean does
    assert after <= KEEP_FACTOR * before  # the regulariser kept the first task
    unregularised = ContinualGenerator(NET.model_copy(update={"beta": 0.0}).config(), NET.method, 0, DemoConfig())
    for records in learner.generator.records:  # the same demonstrations, learned without it
        unregularised.learn(records)
    assert unregularised.dtw[1][0] > KEEP_FACTOR * before  # measured: 5.8 x
    checkpoint = clfd_checkpoint.load(tmp_path / "learner" / "generator.safetensors")
    assert checkpoint.task_names == ["reach-v3", "reach-wall-v3"] and checkpoint.method == NET.method
    assert (tmp_path / "learner" / "demos" / "reach-wall-v3.npz").is_file()
    assert load_generator(versions[-1]).tasks.keys() == {"reach-v3", "reach-wall-v3"}


def _wait_for(subscription, n: int, timeout: float = WAIT_S) -> list:
    samples: list = []
    wait_until(lambda: bool(samples.extend(subscription.drain())) or len(samples) >= n, timeout)
    return samples


def test_driver_charges_the_field_and_its_deadlines_follow_the_budget_service(tmp_path: Path, zenoh_mesh) -> None:
    budget_t, learner_t, driver_t = zenoh_mesh(3)
    keys = Keys(RUN)
    records, _ = record_demonstrations(["reach-v3"], 0, 2, seed=3, config=DemoConfig(points=20))
    generator = ContinualGenerator(NET.model_copy(update={"iterations": 20}).config(), "euler", 0, DemoConfig())
    generator.learn(records)
    payload = encode(generator.message(started_at=0.0))
    learner_t.serve(keys.generator_weights(), lambda _key, _payload: payload)  # a late joiner asks for it
    presets = {"tight": "fixed:0.1", "loose": "fixed:1000"}
    budget = Running(
        BudgetService(
            BudgetSettings(run_id=RUN, out=tmp_path, rerun=False, budget_presets=presets),
            budget_t,
            RecordingTelemetry(),
        )  # fmt: skip
    )
    policy = GeneratorPolicy(load_generator(decode(payload, GeneratorWeights)), ["reach-v3"])
    nominal = get_profile("orin").nominal_ms(policy.executed, policy.units)
    assert 0.1 < nominal < 10  # one Euler step of the small field on Orin: launch-bound, well under a millisecond

    summaries = {}
    for actor_id in presets:
        settings = ClfdDriverSettings(
            run_id=RUN,
            out=tmp_path,
            rerun=False,
            actor_id=actor_id,
            tasks="reach-v3",
            device="orin",
            episodes=2,
            driver_max_episode_steps=30,
        )
        running = Running(ClfdDriverService(settings, driver_t, RecordingTelemetry()))
        running.thread.join(60)  # it stops by itself after its episodes
        summaries[actor_id] = running.finish()
    budget.finish()

    for actor_id, misses in (("tight", 60), ("loose", 0)):
        s = summaries[actor_id]
        assert s["env_steps"] == 60 and s["episodes"] == 2
        assert s["budget_default_steps"] == 0 and s["budget_preset"] == presets[actor_id]
        assert s["deadline_misses"] == misses, actor_id
        assert s["full_latency_ms"] == np.float64(round(nominal, 4))
        assert 0.5 * nominal < s["latency_ms"]["p50"] < 2 * nominal  # the field's charge, jittered
    # every decision missed: the hand never got an action, so it never left its start
    assert summaries["tight"]["final_distance_m"]["mean"] > summaries["loose"]["final_distance_m"]["mean"]


def test_the_stream_plans_children_whose_commands_take_their_settings_back(tmp_path: Path) -> None:
    stream = ClfdStreamSettings(out=tmp_path, demonstrators=2, constraint="fixed:5", episodes=3, net=NET)
    endpoints = [f"tcp/127.0.0.1:{7000 + i}" for i in range(5)]
    children = plan(stream, "run-1", tmp_path, endpoints)
    assert [c for _, c, _ in children] == ["budget", "clfd learner", *["clfd demonstrator"] * 2, "clfd driver"]
    for i, (name, command, settings) in enumerate(children):
        assert load(COMMANDS[command].settings, to_argv(settings), environ={}).settings == settings, name
        assert settings.run_id == "run-1" and settings.zenoh.listen == [endpoints[i]]
        assert settings.zenoh.connect == endpoints[:i]  # each peer connects to the ones started before it
    budget, learner, demo_0, demo_1, driver = (settings for _, _, settings in children)
    assert budget.budget_presets == {"driver-0": "fixed:5"} and learner.net == NET
    assert (demo_0.actor_index, demo_1.actor_index, demo_1.n_actors) == (0, 1, 2)
    assert driver.episodes == 3 and driver.tasks == stream.tasks and driver.run_actors == ["driver-0"]
