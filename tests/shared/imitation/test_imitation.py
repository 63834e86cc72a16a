"""modec.imitation: the BC loss, DAgger's regression step, SAC+BC, and the decay schedules, on known inputs."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from modec.errors import ConfigError
from modec.imitation.config import ImitationConfig, LearningPlan, linear
from modec.imitation.losses import Regression, bc_loss
from modec.sac.config import SACConfig
from modec.sac.learning import SAC


def test_bc_loss_is_the_squared_distance_of_the_tanh_mean_from_the_expert() -> None:
    action = torch.tensor([[0.5, -0.25, 0.0, 0.9], [0.1, 0.2, 0.3, -0.4]])
    expert = torch.tensor([[0.5, 0.25, 0.5, 1.0], [0.1, 0.2, 0.3, -0.4]])
    expected = ((0.5**2 + 0.5**2 + (0.9 - 1.0) ** 2) + 0.0) / 2
    assert bc_loss(torch.atanh(action), expert).item() == pytest.approx(expected, abs=1e-5)
    # leading execution dims (e.g. every depth of RL-AA) average in
    stacked = torch.stack([torch.atanh(action), torch.atanh(expert.clamp(-0.999999, 0.999999))])
    assert bc_loss(stacked, expert).item() == pytest.approx(expected / 2, abs=1e-5)


def test_the_regression_step_brings_the_network_to_the_experts_actions() -> None:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 32), nn.Tanh(), nn.Linear(32, 2))
    obs = torch.randn(64, 3)
    expert = torch.tanh(obs[:, :2] - obs[:, 2:])  # a function the network can learn
    minibatch = {"obs": obs, "expert_action": expert}
    regression = Regression(net.parameters(), lr=1e-2)
    first = regression.update(minibatch, lambda mb: net(mb["obs"]))["bc_loss"]
    for _ in range(300):
        last = regression.update(minibatch, lambda mb: net(mb["obs"]))["bc_loss"]
    assert last < 0.05 * first


class Actor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.mean = nn.Linear(5, 2)
        self.log_std = nn.Parameter(torch.full((2,), -1.0))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.mean(obs), self.log_std.expand(obs.shape[0], -1)


def sac_distance(bc_weight: float, updates: int = 400) -> float:
    torch.manual_seed(1)
    actor = Actor()
    sac = SAC(actor, 5, 2, SACConfig.preset("tiny").replace(critic_hidden=(16,)), seed=0)
    obs = torch.randn(128, 5)
    expert = torch.full((128, 2), 0.6)
    batch = {
        "obs": obs,
        "next_obs": obs,
        "action": torch.zeros(128, 2),
        "reward": torch.ones(128),
        "terminated": torch.zeros(128, dtype=torch.bool),
        "expert_action": expert,
    }
    for _ in range(updates):
        figures = sac.update(batch, bc_weight=bc_weight)
    assert ("bc_loss" in figures) == (bc_weight > 0)
    with torch.no_grad():
        return float((torch.tanh(actor(obs)[0]) - expert).square().sum(-1).mean())


def test_sac_with_the_bc_term_moves_the_actor_to_the_expert_and_without_it_does_not() -> None:
    assert sac_distance(2.0) < 0.2 * sac_distance(0.0)


def test_schedules_decay_linearly_and_refuse_to_grow() -> None:
    assert [linear(1.0, 0.0, 4, t) for t in (0, 1, 2, 4, 9)] == [1.0, 0.75, 0.5, 0.0, 0.0]
    assert linear(1.0, 0.2, 0, 0) == 0.2
    config = ImitationConfig(beta_start=1.0, beta_final=0.0, beta_decay_steps=2000, bc_weight=2.0, bc_decay_steps=100)
    assert config.beta_at(500) == 0.75 and config.bc_weight_at(50) == 1.0 and config.bc_weight_at(1e9) == 0.0
    plan = LearningPlan("sac-bc", config)
    assert plan.sac_bc_weight(0) == 2.0 and LearningPlan("dagger", config).sac_bc_weight(0) == 0.0
    with pytest.raises(ConfigError, match="beta decays"):
        ImitationConfig(beta_start=0.2, beta_final=0.5)
    with pytest.raises(ConfigError, match="the weight decays"):
        ImitationConfig(bc_weight=0.1, bc_final_weight=0.5)
    assert math.isclose(LearningPlan().imitation.beta_start, 1.0)


def test_the_l1_distance_is_absolute_and_its_gradient_does_not_fade_near_the_label() -> None:
    action = torch.tensor([[0.5, -0.25, 0.0, 0.9]])
    expert = torch.tensor([[0.5, 0.25, 0.01, 1.0]])
    assert bc_loss(torch.atanh(action), expert, "l1").item() == pytest.approx(0.5 + 0.01 + 0.1, abs=1e-5)
    with pytest.raises(ValueError, match="l1 or l2"):
        bc_loss(action, expert, "huber")
    mean = torch.atanh(action).requires_grad_(True)  # the third dim is 0.01 off: l2's pull on it is 50x smaller
    bc_loss(mean, expert, "l2").backward()
    l2 = mean.grad[0, 2].abs().item()
    mean.grad = None
    bc_loss(mean, expert, "l1").backward()
    assert mean.grad[0, 2].abs().item() == pytest.approx(1.0) and l2 == pytest.approx(0.02)


def test_the_regression_follows_its_learning_rate_schedule() -> None:
    config = ImitationConfig(lr=1e-3, lr_final=1e-4, lr_decay_steps=1000)
    assert [config.lr_at(t) for t in (0, 500, 1000, 5000)] == pytest.approx([1e-3, 5.5e-4, 1e-4, 1e-4])
    assert ImitationConfig(lr=1e-3).lr_at(10**6) == 1e-3  # no lr_final: no decay
    with pytest.raises(ConfigError, match="lr_final"):
        ImitationConfig(lr=1e-3, lr_final=1e-2)
    net = nn.Linear(3, 2)
    regression = Regression(net.parameters(), lr=1e-3, distance="l1")
    minibatch = {"obs": torch.randn(8, 3), "expert_action": torch.zeros(8, 2)}
    regression.update(minibatch, lambda mb: net(mb["obs"]), lr=2.5e-4)
    assert regression.optimizer.param_groups[0]["lr"] == 2.5e-4
