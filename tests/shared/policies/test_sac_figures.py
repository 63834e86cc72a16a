"""modec.policies.sac: the figures an acting schedule reports in each learning mode are the ones the
dashboard plots for it (no plot stays empty, none is missing)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from modec.imitation.config import LEARNING_MODES, LearningPlan
from modec.policies import get_builder
from modec.policies.sac import REPORTED, SAC_FIGURES, ActingUpdate, acting_schedule, learning_figures
from modec.reporting.dashboard import layout
from modec.sac.config import SACConfig
from modec.sac.learning import SAC


class Actor(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Linear(5, 4)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.body(obs).chunk(2, dim=-1)
        return mean, log_std


@pytest.mark.parametrize("mode", LEARNING_MODES)
def test_an_acting_update_reports_what_its_mode_plots(mode: str) -> None:
    config = SACConfig.preset("tiny").replace(critic_hidden=(16,))
    plan = LearningPlan(mode)  # type: ignore[arg-type]
    sac = SAC(Actor(), 5, 2, config, seed=0)
    schedule = acting_schedule("sac", config, plan)
    update = ActingUpdate(sac, plan, schedule, done=lambda: 0)
    obs = torch.randn(32, 5)
    batch = {
        "obs": obs,
        "next_obs": obs,
        "action": torch.zeros(32, 2),
        "reward": torch.ones(32),
        "terminated": torch.zeros(32, dtype=torch.bool),
        "expert_action": torch.full((32, 2), 0.5),
    }
    reported = set(update(batch))
    assert reported == REPORTED[mode] & SAC_FIGURES.keys()
    plotted = learning_figures(get_builder("static").figures, mode)["sac"]
    assert set(plotted) == reported


def test_the_dashboard_plots_the_critic_under_sac_and_only_the_regression_under_dagger() -> None:
    def titles(mode: str) -> set[str]:
        tabs = layout(["orin-0"], learning_figures(get_builder("static").figures, mode))
        return {plot.title for tab in tabs for plot in tab.plots}

    assert any("critic loss" in t for t in titles("sac")) and not any("behaviour cloning" in t for t in titles("sac"))
    assert any("behaviour cloning loss" in t for t in titles("dagger"))
    assert not any("critic loss" in t or "temperature" in t for t in titles("dagger"))
