"""The pixel configuration: real Meta-World frames, the conv base network's masks and shapes (the
cost model's twins), one episode of each policy, and a SAC update with the pixel critic."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.emulation.twins import full_network_units
from modec.envs import MultiTaskEnv
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.networks import make_base
from modec.policies.pixels import PixelModularActor, split
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

TASKS = ("reach-v3", "button-press-v3")
NET = ModularNetConfig()
SIZE = NET.image_size


@pytest.fixture(scope="module")
def env() -> Iterator[MultiTaskEnv]:
    with MultiTaskEnv(TASKS, (0, 1), seed=0, max_episode_steps=8, obs="pixels", image_size=SIZE) as env:
        yield env


def test_frames_are_real_upright_images_followed_by_the_task_one_hot(env: MultiTaskEnv) -> None:
    obs = env.reset()
    assert obs.dtype == np.uint8 and obs.shape == (3 * SIZE * SIZE + 2,) and env.obs_dim == obs.shape[0]
    image = obs[: 3 * SIZE * SIZE].reshape(3, SIZE, SIZE)
    assert image.std() > 10  # a scene, not a blank buffer
    assert obs[-2:].tolist() == [1, 0]
    moved = env.step(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32)).next_obs
    assert not np.array_equal(moved[:-2], obs[:-2])  # the frame follows the simulation
    with MultiTaskEnv(TASKS, (0, 1), seed=0, obs="pixels", image_size=SIZE) as twin:
        assert np.array_equal(twin.reset(), obs)  # reproducible given the seed
    second = env.reset()  # the next task
    assert second[-2:].tolist() == [0, 1] and not np.array_equal(second[:-2], obs[:-2])


def observations(n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (n, 3 * SIZE * SIZE + 2), generator=g, dtype=torch.uint8)
    obs[:, -2:] = torch.tensor([0, 1], dtype=torch.uint8)
    return obs


def test_the_conv_network_has_the_twins_shapes_and_masks_like_the_state_one() -> None:
    torch.manual_seed(0)
    net = PixelModularActor(2, 4, NET).eval()
    # modules: [3x3, 1, 128 / 128 / 256 / 256] on 16, 8, 4, 2 px maps, as the cost model charges them
    assert [tuple(w.shape[1:3]) for w in net.module_weight] == [(128, 64), (128, 128), (256, 128), (256, 256)]
    sizes = []
    original = net._run_modules
    net._run_modules = lambda layer, x, which: sizes.append(out := original(layer, x, which)) or out  # type: ignore[method-assign]
    obs = observations(3)
    mean, log_std = net(obs)
    assert mean.shape == log_std.shape == (3, 4) and net.routing[-1].out_features == 52
    assert [s.shape[-1] for s in sizes] == [16, 8, 4, 2]
    net._run_modules = original  # type: ignore[method-assign]
    mask = torch.zeros(4, 4, dtype=torch.bool)
    mask[:, 2] = True
    mask[0, 0] = True
    with torch.no_grad():
        skipped = net(obs, mask)[0]
        per_row = net(obs, mask.expand(3, 4, 4).clone())[0]
        torch.testing.assert_close(skipped, per_row, rtol=1e-4, atol=1e-5)
        for layer in range(4):  # modules that did not run cannot matter
            net.module_weight[layer][~mask[layer]] = torch.nan
        assert torch.equal(net(obs, mask)[0], skipped)
    image, onehot = split(obs, SIZE)
    assert image.shape == (3, 3, SIZE, SIZE) and float(image.max()) <= 1.0 and onehot.tolist() == [[0, 1]] * 3


@pytest.mark.parametrize("policy", ["static", "modec"])
def test_each_policy_runs_an_episode_on_pixels_charged_as_the_seeds_network(env: MultiTaskEnv, policy: str) -> None:
    torch.manual_seed(0)
    spec = EnvSpec.of_env(env)
    assert spec.pixels and spec.n_tasks == 2
    acting = get_builder(policy).make_policy(spec, NET, device="orin", seed=0)
    rollout = Rollout(env, acting, get_profile("orin"), seed=0)
    records = [rollout.step(12.0, 0) for _ in range(8)]
    assert rollout.stats.episodes == 1 and records[-1].truncated
    assert all(r.obs.dtype == np.uint8 for r in records)
    full = get_profile("orin").nominal_ms(full_network_units(NET), acting.units)
    assert full == pytest.approx(11.64, abs=0.01)  # the twin is the network that runs
    spec_columns = get_builder(policy).spec(spec, NET)
    assert spec_columns["obs"].dtype == "uint8" and spec_columns["obs"].shape == (spec.obs_dim,)


def test_sac_updates_the_pixel_network_with_the_pixel_critic() -> None:
    torch.manual_seed(0)
    spec = EnvSpec.of_tasks(",".join(TASKS), "pixels", SIZE)
    builder = get_builder("static")
    learner = builder.make_learner(spec, NET, SACConfig.preset("tiny").replace(batch_size=4, learning_starts=4), seed=0)
    replay = ReplayBuffer(builder.spec(spec, NET), capacity=16, seed=0)
    rows = builder.spec(spec, NET).allocate(8, builder.spec(spec, NET).replay)
    rows["obs"][:] = rows["next_obs"][:] = observations(8).numpy()
    replay.add(rows)
    (schedule,) = learner.schedules
    before = [p.detach().clone() for p in learner.network.parameters()]
    info = learner.update(schedule, replay.sample(4, schedule.columns))
    assert all(np.isfinite(v) for v in info.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.network.parameters(), strict=True))
    assert make_base(spec, NET).__class__ is PixelModularActor
