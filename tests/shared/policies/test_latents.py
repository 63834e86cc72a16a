"""Every policy acts and learns on encoded observations (``--encoder``): a latent, then the one-hot."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, available, get_builder
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

LATENT, N_TASKS = 16, 3
ENV = EnvSpec.of_tasks("reach,button-press,door-lock", "pixels", 64, latent_size=LATENT)
SMALL = ModularNetConfig(hidden=16, routing_hidden=16, head_hidden=(32,))


def test_an_encoded_spec_is_a_float_state_of_the_latent() -> None:
    assert (ENV.obs_dim, ENV.state_dim, ENV.n_tasks, ENV.pixels, ENV.obs_dtype) == (19, 16, 3, False, "float32")


@pytest.mark.parametrize("name", available())
def test_every_policy_acts_and_learns_on_latents(name: str) -> None:
    torch.manual_seed(0)
    builder = get_builder(name)
    policy = builder.make_policy(ENV, SMALL, "orin", 0)
    obs = np.concatenate([np.random.default_rng(0).normal(size=LATENT), [0.0, 1.0, 0.0]]).astype(np.float32)
    out = policy.act(obs, constraint_ms=12.0)
    assert out.action.shape == (4,) and np.isfinite(out.action).all()
    learner = builder.make_learner(ENV, SMALL, SACConfig.preset("tiny"), seed=0)
    spec = builder.spec(ENV, SMALL)
    replay = ReplayBuffer(spec, capacity=256, seed=0)
    rows = spec.allocate(200, spec.replay)
    rng = np.random.default_rng(1)
    for column in ("obs", "next_obs"):
        rows[column][:, :LATENT] = rng.normal(size=(200, LATENT))
        rows[column][:, LATENT + 1] = 1.0
    for column, value in out.executed.items():  # what the policy executed, on every row
        rows[column][:] = value
    rows["reward"][:] = rng.random(200)
    replay.add(rows)
    for schedule in learner.schedules:
        info = learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
        assert all(np.isfinite(v) for v in info.values() if isinstance(v, float)), (schedule.name, info)
