"""Tests for modec.acting.lockstep.LockstepRollout with real Meta-World envs and real policies."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modec.acting.lockstep import LockstepRollout
from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.envs import SEED_TASKS, MultiTaskEnv
from modec.policies import EnvSpec, get_builder
from modec.topology import ModularNetConfig

TASKS = SEED_TASKS[:2]
EPISODE = 15
SEED = 5
GOALS = {0: (3, 17), 1: (8, 41)}
GENEROUS_MS = 1000.0
IMPOSSIBLE_MS = 1.0


def lane_envs() -> list[MultiTaskEnv]:
    return [
        MultiTaskEnv(TASKS, [t], seed=SEED, max_episode_steps=EPISODE, goals={t: GOALS[t]}, end_on_success=True)
        for t in (0, 1)
    ]


def policy(name: str = "static"):
    torch.manual_seed(0)
    env = EnvSpec(39 + len(TASKS))
    return get_builder(name).make_policy(env, ModularNetConfig(), device="orin", seed=0)


def run_lanes(rollout: LockstepRollout, constraint: float) -> list:
    steps = []
    while active := rollout.active:
        steps += rollout.step(active, [constraint] * len(active))
    return steps


def test_lanes_run_the_episodes_one_env_visiting_the_tasks_in_turn_runs() -> None:
    acting = policy()
    envs = lane_envs()
    lanes = run_lanes(LockstepRollout(envs, acting, get_profile("orin"), episodes=[2, 2], seed=SEED), GENEROUS_MS)
    ended = {(s.goal.task_id, s.episode): s for s in lanes if s.done}
    assert sorted(ended) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert [ended[(t, i)].goal.variation for t in (0, 1) for i in (0, 1)] == [3, 17, 8, 41]
    # the same episodes, one at a time, in one env visiting the tasks round-robin (task 0's first goal,
    # task 1's first, task 0's second, ...)
    one = MultiTaskEnv(TASKS, [0, 1], seed=SEED, max_episode_steps=EPISODE, goals=GOALS, end_on_success=True)
    rollout = Rollout(one, acting, get_profile("orin"), seed=SEED, deterministic=True)
    order = [(0, 0), (1, 0), (0, 1), (1, 1)]
    for key in order:
        goal, steps = one.goal, 0
        while True:
            r = rollout.step(GENEROUS_MS, 0)
            steps += 1
            if r.terminated or r.truncated:
                break
        lane = ended[key]
        assert goal.variation == lane.goal.variation and goal.position == lane.goal.position
        assert steps == lane.episode_steps and rollout.stats.last_success == lane.success
        # the batched forward and the batch-1 one agree to float rounding, and so do the episodes
        assert rollout.stats.last_return == pytest.approx(lane.episode_return, rel=1e-3)
    for env in [*envs, one]:
        env.close()


def test_a_miss_holds_the_lanes_own_previous_action() -> None:
    envs = lane_envs()
    rollout = LockstepRollout(envs, policy(), get_profile("orin"), episodes=[1, 1], seed=SEED)
    steps = run_lanes(rollout, IMPOSSIBLE_MS)
    assert steps and all(s.deadline_miss for s in steps)  # every action held: zeros from each episode's start
    twin = lane_envs()
    for lane, env in enumerate(twin):
        env.reset()
        expected = 0.0
        for _ in range(EPISODE):
            result = env.step(np.zeros(4, dtype=np.float32))
            expected += result.reward
            if result.terminated or result.truncated:
                break
        assert [s for s in steps if s.lane == lane and s.done][0].episode_return == pytest.approx(expected)
        env.close()
    for env in envs:
        env.close()


def test_lanes_stop_after_their_own_episodes_and_charge_from_their_own_jitter() -> None:
    acting = policy()  # the full network every step: a charge differs only by its jitter draw
    both_envs, alone_envs = lane_envs(), lane_envs()
    both = LockstepRollout(both_envs, acting, get_profile("nano"), episodes=[1, 3], seed=SEED)
    steps = run_lanes(both, 30.0)
    assert sum(s.done for s in steps if s.lane == 0) == 1 and sum(s.done for s in steps if s.lane == 1) == 3
    assert both.active == []
    with pytest.raises(ValueError, match="have run all their episodes"):
        both.step([1], [30.0])
    # lane 1 alone (lane 0 done at once): its charges are the same draws whatever runs beside it
    alone = LockstepRollout(alone_envs, acting, get_profile("nano"), episodes=[1, 3], seed=SEED)
    first = alone.lanes[0]
    first.finished = first.episodes  # lane 0 never steps
    alone_steps = run_lanes(alone, 30.0)
    jitter = [s.latency.total_ms for s in steps if s.lane == 1]
    jitter_alone = [s.latency.total_ms for s in alone_steps]
    assert len(jitter) == len(jitter_alone) > 0
    np.testing.assert_allclose(jitter, jitter_alone)
    for env in [*both_envs, *alone_envs]:
        env.close()
