"""``act_batch``: one decision per row, the one ``act`` makes for that row alone (lockstep evaluation's path)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modec.emulation.devices import get_profile
from modec.imitation.config import LearningPlan
from modec.policies import EnvSpec, available, get_builder
from modec.policies.base import act_batch
from modec.policies.modec.config import ModecConfig
from modec.policies.modec.learning import ModecLearner
from modec.policies.networks import STATE_DIM
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

NET = ModularNetConfig()
ENV = EnvSpec(STATE_DIM + 10)
L, M = NET.layers, NET.modules


def observations(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, ENV.obs_dim)).astype(np.float32)
    obs[:, STATE_DIM:] = np.eye(10, dtype=np.float32)[rng.integers(0, 10, n)]
    return obs


def assert_same_decisions(policy, obs: np.ndarray, constraints: np.ndarray) -> list:
    batch = act_batch(policy, obs, constraints, deterministic=True)
    alone = [policy.act(o, float(c), deterministic=True) for o, c in zip(obs, constraints, strict=True)]
    assert len(batch) == len(obs)
    for row, (b, a) in enumerate(zip(batch, alone, strict=True)):
        assert b.action.dtype == np.float32 and b.action.shape == a.action.shape
        np.testing.assert_allclose(b.action, a.action, atol=1e-5, err_msg=f"row {row}")
        assert b.executed.keys() == a.executed.keys()
        for name in a.executed:
            assert np.array_equal(b.executed[name], a.executed[name]), (row, name)
        assert {k: dict(v) for k, v in b.trace.units.items()} == {k: dict(v) for k, v in a.trace.units.items()}
        assert b.trace.executed_fraction == pytest.approx(a.trace.executed_fraction)
    return batch


def fitted_modec():
    torch.manual_seed(0)
    policy = get_builder("modec").make_policy(ENV, NET, device="orin", seed=0)
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(adapter_epochs=30), seed=0)
    counts = torch.randint(1, M + 1, (500, L)).float() / M
    learner.fit_adapter("orin", counts, 1.0 + counts @ torch.tensor([5.5, 2.8, 1.5, 0.8]))
    policy.network.adapters["orin"].load_state_dict(learner.network.adapters["orin"].state_dict())
    return policy


def test_modec_decides_every_row_as_alone_at_every_constraint() -> None:
    policy = fitted_modec()
    constraints = np.array([4.0, 6.0, 7.0, 8.0, 10.0, 12.0, 50.0, np.inf] * 2)
    batch = assert_same_decisions(policy, observations(len(constraints)), constraints)
    budgets = [int(out.executed["module_budget"]) for out in batch]
    # the constraints reach from the smallest budget (nothing fits) to the full network (no deadline)
    assert budgets[0] == L and budgets[7] == L * M and len(set(budgets)) > 3


def test_dsnet_decides_every_row_as_alone_while_sampling_and_once_fitted() -> None:
    torch.manual_seed(0)
    builder = get_builder("dsnet")
    obs, constraints = observations(12, seed=3), np.array([2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0, np.inf] + [5.0] * 4)
    # while sampling, widths are drawn in row order from the policy's stream: twins draw the same ones
    one, two = (builder.make_policy(ENV, NET, device="orin", seed=4) for _ in range(2))
    two.network.load_state_dict(one.network.state_dict())
    alone = [one.act(o, float(c), deterministic=True) for o, c in zip(obs, constraints, strict=True)]
    batch = act_batch(two, obs, constraints, deterministic=True)
    assert [int(b.executed["width_option"]) for b in batch] == [int(a.executed["width_option"]) for a in alone]
    for a, b in zip(alone, batch, strict=True):
        np.testing.assert_allclose(b.action, a.action, atol=1e-5)
    # fitted: the largest width whose bound fits each row's constraint
    one.network.latency.fit("orin", np.arange(5).repeat(20), np.linspace(2.0, 14.0, 5).repeat(20), 0.97)
    options = [int(out.executed["width_option"]) for out in assert_same_decisions(one, obs, constraints)]
    assert options[0] == 0 and options[7] == 4 and len(set(options)) > 2


def test_d2nn_decides_every_row_as_alone_once_its_table_is_fitted() -> None:
    torch.manual_seed(0)
    policy = get_builder("d2nn").make_policy(ENV, NET, device="orin", seed=0)
    rng = np.random.default_rng(0)
    counts = rng.integers(1, M + 1, (500, L))
    policy.network.latency.fit("orin", counts, 2.0 + counts @ np.array([1.5, 1.0, 0.8, 0.5]), quantile=0.97)
    constraints = np.array([3.0, 5.0, 6.0, 7.0, 8.0, 9.0, 11.0, 14.0, np.inf, 1.0])
    batch = assert_same_decisions(policy, observations(len(constraints), seed=5), constraints)
    modules = [int(out.executed["module_mask"].sum()) for out in batch]
    assert modules[8] == L * M and len(set(modules)) > 3


def test_rlaa_decides_every_row_as_alone_while_sampling_and_once_fitted() -> None:
    torch.manual_seed(0)
    builder = get_builder("rlaa")
    obs, constraints = observations(10, seed=6), np.array([1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 20.0, np.inf, 5.0])
    one, two = (builder.make_policy(ENV, NET, device="orin", seed=7) for _ in range(2))
    two.network.load_state_dict(one.network.state_dict())
    alone = [one.act(o, float(c), deterministic=True) for o, c in zip(obs, constraints, strict=True)]
    batch = act_batch(two, obs, constraints, deterministic=True)
    assert [int(b.executed["depth_option"]) for b in batch] == [int(a.executed["depth_option"]) for a in alone]
    with torch.no_grad():  # fitted: each depth's bound, the deeper the dearer
        table = one.network.latency
        table.bound_ms[one.row] = torch.linspace(2.0, 12.0, one.depths)
        table.fitted[one.row] = True
    depths = [int(out.executed["depth_option"]) for out in assert_same_decisions(one, obs, constraints)]
    assert depths[8] == one.depths - 1 and len(set(depths)) > 1


def test_drnet_decides_every_row_as_alone_once_its_table_is_fitted() -> None:
    torch.manual_seed(0)
    policy = get_builder("drnet").make_policy(ENV, NET, device="orin", seed=0)
    profile, rng = get_profile("orin"), np.random.default_rng(0)
    counts, latency = [], []
    for obs in observations(150, seed=8):  # its own sampling-phase decisions, charged by the device
        out = policy.act(obs, 12.0)
        counts.append(out.executed["branch_mask"].sum(-1))
        latency.append(profile.charge(out.trace, rng).total_ms)
    policy.network.latency.fit("orin", np.array(counts), np.array(latency), 0.97)
    constraints = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 12.0, np.inf, 3.5])
    batch = assert_same_decisions(policy, observations(len(constraints), seed=9), constraints)
    ran = [int(out.executed["branch_mask"].sum()) for out in batch]
    assert ran[8] == batch[8].executed["branch_mask"].size and len(set(ran)) > 2


@pytest.mark.parametrize("name", ["static", "modec"])
def test_the_obs_norm_wrapper_normalises_every_row_as_alone(name: str) -> None:
    builder = type(get_builder(name))(None, LearningPlan(), obs_norm=True)
    policy = builder.build_policy(ENV, NET, "orin", 0)
    with torch.no_grad():  # statistics that change the observations
        policy.normalizer.mean.fill_(0.5)
        policy.normalizer.std.fill_(2.0)
    assert_same_decisions(policy, observations(6, seed=1), np.full(6, np.inf))  # no deadline: no budget drawn


@pytest.mark.parametrize("name", sorted(available()))
def test_every_policy_gives_one_decision_per_row(name: str) -> None:
    """Policies without a batched forward decide row by row: the same interface either way."""
    torch.manual_seed(0)
    policy = get_builder(name).make_policy(ENV, NET, device="orin", seed=0)
    obs = observations(5, seed=2)
    batch = act_batch(policy, obs, np.full(5, 1000.0), deterministic=True)
    assert [out.action.shape for out in batch] == [(ENV.action_dim,)] * 5
    assert all(np.isfinite(out.action).all() and np.abs(out.action).max() <= 1.0 for out in batch)
