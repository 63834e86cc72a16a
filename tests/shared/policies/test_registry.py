"""The policy registry and the ``static`` builder: spec, acting policy, learner, all from one name."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modec.errors import ConfigError
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, available, get_builder
from modec.policies.networks import STATE_DIM, SoftModularActor
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import core_columns

N_TASKS, ACTION_DIM = 10, 4
ENV = EnvSpec(STATE_DIM + N_TASKS, ACTION_DIM)
SMALL = ModularNetConfig(hidden=16, routing_hidden=16, head_hidden=(32,))


def test_registry_lists_the_built_policies_and_refuses_unknown_names() -> None:
    names = ("static", "modec", "dsnet", "d2nn", "drnet", "rlaa")
    assert available() == names
    assert all(get_builder(name).name == name for name in names)
    for name in ("Static", "full", ""):
        with pytest.raises(ConfigError, match="is unknown; available: static, modec, dsnet, d2nn, drnet, rlaa"):
            get_builder(name)


def test_static_spec_is_the_core_columns_plus_the_module_mask() -> None:
    spec = get_builder("static").spec(ENV, SMALL)
    assert [c.name for c in spec.core] == [c.name for c in core_columns(ENV.obs_dim, ACTION_DIM)]
    assert [(c.name, c.dtype, c.shape) for c in spec.executed] == [("module_mask", "bool", (4, 4))]
    for name in ("constraint_ms", "encoder_ms", "selection_ms", "adapter_ms", "base_ms", "deadline_miss"):
        assert name in spec.wire_names  # kept through to the replay
    assert [c.name for c in spec.replay][-1] == "device_id"


def test_static_policy_acts_and_reports_the_full_mask() -> None:
    torch.manual_seed(0)
    policy = get_builder("static").make_policy(ENV, SMALL)
    assert policy.name == "static" and isinstance(policy.network, SoftModularActor)
    obs = np.zeros(ENV.obs_dim, dtype=np.float32)
    obs[STATE_DIM] = 1.0
    out = policy.act(obs, constraint_ms=12.0)
    assert out.action.shape == (ACTION_DIM,) and (abs(out.action) < 1).all()
    assert out.trace.executed_fraction == 1.0 and out.trace.wall_ms["base"] > 0
    assert out.executed["module_mask"].all() and out.executed["module_mask"].shape == (4, 4)
    det = [policy.act(obs, 12.0, deterministic=True).action for _ in range(2)]
    assert (det[0] == det[1]).all()


def test_static_learner_trains_from_its_schedule_columns_of_a_real_replay() -> None:
    builder = get_builder("static")
    spec = builder.spec(ENV, SMALL)
    sac = SACConfig.preset("tiny")
    torch.manual_seed(0)
    learner = builder.make_learner(ENV, SMALL, sac, seed=0)
    (schedule,) = learner.schedules
    assert (schedule.ratio, schedule.batch_size, schedule.learning_starts) == (0.5, 32, 64)
    assert set(schedule.columns) == {"obs", "action", "reward", "next_obs", "terminated"}
    replay = ReplayBuffer(spec, capacity=128, seed=0)
    rows = spec.allocate(100, spec.replay)
    rows["obs"][:, STATE_DIM] = rows["next_obs"][:, STATE_DIM] = 1.0
    rows["reward"][:] = np.linspace(0, 1, 100)
    replay.add(rows)
    before = [p.detach().clone() for p in learner.network.parameters()]
    info = learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
    assert set(info) >= {"critic_loss", "actor_loss", "alpha", "entropy"}
    assert learner.updates == learner.done("sac") == 1
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.network.parameters(), strict=True))
    described = learner.describe()
    assert described["sac"]["batch_size"] == 32 and described["schedules"]["sac"]["ratio"] == 0.5
