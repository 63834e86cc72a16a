"""Tests for modec.acting.rollout.Rollout with a real Meta-World MultiTaskEnv and the static policy."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.envs import SEED_TASKS, MultiTaskEnv
from modec.policies import EnvSpec, get_builder
from modec.topology import ModularNetConfig

TASKS = SEED_TASKS[:2]
EPISODE = 20
SEED = 3
GENEROUS_MS = 1000.0  # far above Orin's ~12 ms full-network charge
IMPOSSIBLE_MS = 1.0  # far below it


def make_env(task_ids: tuple[int, ...] = (0,)) -> MultiTaskEnv:
    return MultiTaskEnv(TASKS, task_ids=task_ids, seed=SEED, max_episode_steps=EPISODE)


@pytest.fixture
def env() -> Iterator[MultiTaskEnv]:
    with make_env() as env:
        yield env


@pytest.fixture
def twin() -> Iterator[MultiTaskEnv]:
    """A twin of ``env`` (same seed) that replays the recorded actions."""
    with make_env() as twin:
        yield twin


def make_rollout(env: MultiTaskEnv, device: str = "orin", seed: int = SEED) -> Rollout:
    torch.manual_seed(0)
    policy = get_builder("static").make_policy(EnvSpec(env.obs_dim, env.action_dim), ModularNetConfig())
    return Rollout(env, policy, get_profile(device), seed=seed)


def replay_matches(twin: MultiTaskEnv, records) -> None:
    """The twin env, given the recorded actions, sees the recorded observations and rewards:
    so the recorded action is what the rollout's env really received."""
    twin_obs = twin.reset()
    for r in records:
        assert (r.obs == twin_obs).all(), r.env_step
        result = twin.step(r.action)
        assert (result.next_obs == r.next_obs).all() and result.reward == r.reward, r.env_step
        twin_obs = twin.reset() if result.truncated or result.terminated else result.next_obs


def test_in_time_steps_execute_the_policys_action_and_misses_hold_it(env, twin) -> None:
    rollout = make_rollout(env)
    constraints = [GENEROUS_MS] * 6 + [IMPOSSIBLE_MS, IMPOSSIBLE_MS, GENEROUS_MS, IMPOSSIBLE_MS]
    records = []
    for i, constraint in enumerate(constraints):
        obs = rollout.obs
        # the policy's draw for this step, from the same noise state the rollout will use
        state = rollout.policy.rng.bit_generator.state
        drawn = rollout.policy.act(obs, constraint).action
        rollout.policy.rng.bit_generator.state = state
        r = rollout.step(constraint, policy_version=4)
        records.append(r)
        assert r.env_step == i and rollout.env_step == i + 1
        assert r.task_id == 0 and r.policy_version == 4 and r.constraint_ms == constraint
        assert (r.obs == obs).all() and r.action.dtype == np.float32
        assert r.latency.total_ms == pytest.approx(12.0, rel=0.3)  # Orin's full network
        assert r.executed_fraction == 1.0
        assert r.deadline_miss == (constraint == IMPOSSIBLE_MS)
        held = records[i - 1].action if i else np.zeros(4, np.float32)
        assert (r.action == (held if r.deadline_miss else drawn)).all(), i
    # the policy really acted: in-time actions differ from step to step and from zero
    assert len({r.action.tobytes() for r in records[:6]}) == 6
    assert (records[7].action == records[5].action).all()
    replay_matches(twin, records)


def test_every_step_misses_under_an_impossible_constraint(env, twin) -> None:
    rollout = make_rollout(env)
    records = [rollout.step(IMPOSSIBLE_MS, policy_version=0) for _ in range(EPISODE + 3)]
    assert all(r.deadline_miss and r.latency.total_ms > IMPOSSIBLE_MS for r in records)
    # the held action is the episode's initial zero, all the way
    assert all((r.action == 0).all() for r in records)
    replay_matches(twin, records)


def test_episode_boundary_resets_the_held_action_to_zero() -> None:
    with make_env(task_ids=(0, 1)) as env:
        rollout = make_rollout(env)
        records = [rollout.step(GENEROUS_MS, policy_version=0) for _ in range(EPISODE)]
        last = records[-1]
        assert last.truncated and not any(r.truncated or r.terminated for r in records[:-1])
        assert not last.deadline_miss and not (last.action == 0).all()
        assert rollout.episode_started and rollout.stats.episodes == 1
        assert rollout.stats.last_return == pytest.approx(sum(r.reward for r in records))
        assert (rollout.previous_action == 0).all()
        # the first step of the next episode misses: the env gets zero, not the last action
        first = rollout.step(IMPOSSIBLE_MS, policy_version=0)
        assert first.deadline_miss and (first.action == 0).all()
        assert first.env_step == EPISODE and first.task_id == 1  # round-robin to the second task
        assert first.obs[39 + 1] == 1.0 and first.obs[39] == 0.0
        assert not rollout.episode_started
        # a second episode, then back to the first task
        more = [rollout.step(GENEROUS_MS, policy_version=1) for _ in range(EPISODE - 1)]
        assert more[-1].truncated and rollout.stats.episodes == 2
        assert rollout.stats.success_rate == rollout.stats.successes / 2
        assert rollout.step(GENEROUS_MS, policy_version=1).task_id == 0
        assert rollout.env_step == 2 * EPISODE + 1


def test_latency_jitter_is_seeded_by_the_rollout_seed(env) -> None:
    def latencies(seed: int) -> list[float]:
        rollout = make_rollout(env, device="xavier", seed=seed)
        return [rollout.step(IMPOSSIBLE_MS, 0).latency.total_ms for _ in range(9)]

    first = latencies(1)
    assert first == latencies(1) and first != latencies(2)
    assert np.median(first) == pytest.approx(18.0, rel=0.1)  # Xavier is 1.5x Orin


def test_every_row_carries_the_experts_label_and_dagger_executes_it_on_its_share_of_steps(env, twin) -> None:
    rollout = make_rollout(env)
    rollout.experts = True
    labels = make_env()  # the same env again: the expert's action for the same observations
    labels.reset()
    records = []
    for share in (0.0, 1.0, 0.5):
        rollout.expert_share = share
        for _ in range(EPISODE):
            records.append(rollout.step(GENEROUS_MS, 0))
    replay_matches(twin, records)  # what the env received is what was recorded, expert or policy
    for r in records:  # the label is the expert's action for the row's own observation
        assert np.array_equal(r.expert_action, labels.expert_action(r.obs))
        if r.expert_acted:
            assert np.array_equal(r.action, r.expert_action)
    acted = [r.expert_acted for r in records]
    assert not any(acted[:EPISODE]) and all(acted[EPISODE : 2 * EPISODE])
    assert 0 < sum(acted[2 * EPISODE :]) < EPISODE  # beta 0.5: some steps, not all
    labels.close()


def test_a_missed_deadline_holds_the_previous_action_whoever_proposed_it(env) -> None:
    rollout = make_rollout(env)
    rollout.experts, rollout.expert_share = True, 1.0
    first = rollout.step(GENEROUS_MS, 0)
    held = rollout.step(IMPOSSIBLE_MS, 0)
    assert first.expert_acted and held.expert_acted and held.deadline_miss
    assert np.array_equal(held.action, first.action)  # the expert's proposal was not executed: the hold was


def test_the_mean_action_is_the_deterministic_one() -> None:
    with make_env() as a, make_env() as b:
        sampled, mean, greedy = make_rollout(a), make_rollout(b), make_rollout(make_env())
        mean.mean_action, greedy.deterministic = True, True
        for _ in range(5):
            s, m, g = sampled.step(GENEROUS_MS, 0), mean.step(GENEROUS_MS, 0), greedy.step(GENEROUS_MS, 0)
            assert np.array_equal(m.action, g.action) and not np.array_equal(s.action, m.action)
        greedy.env.close()
