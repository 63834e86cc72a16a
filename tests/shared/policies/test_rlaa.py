"""The rlaa policy without processes: twins, depths really skipped, the high-level pick, learning."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import PROFILES, device_index, get_profile
from modec.envs import MultiTaskEnv
from modec.errors import ConfigError
from modec.learning.checkpoint import flatten_state, unflatten_state
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.networks import STATE_DIM
from modec.policies.rlaa import RLAAConfig
from modec.policies.rlaa.acting import depth_units, head_unit, trunk_unit
from modec.policies.rlaa.learning import RLAALearner
from modec.policies.rlaa.networks import RATIO_CAP, LowLevelNetwork, allowed_depths, depth_features
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

ENV = EnvSpec(STATE_DIM + 10)
NET = ModularNetConfig()
RLAA = RLAAConfig()
BUILDER = get_builder("rlaa")
PIXEL_SIZE = 32


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # batch-1 and small-batch work: threads only contend on this machine


def observations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, ENV.obs_dim, generator=g)
    obs[:, STATE_DIM:] = torch.nn.functional.one_hot(torch.randint(0, 10, (n,), generator=g), 10).float()
    return obs


def pixel_observations(n: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (n, 3 * PIXEL_SIZE**2 + 2), generator=g, dtype=torch.uint8)
    obs[:, -2:] = torch.tensor([0, 1], dtype=torch.uint8)
    return obs


def fit_table(policy_or_network, device: str, bounds: list[float]) -> None:
    """Give ``device`` a latency table whose depth i bounds at ``bounds[i]``."""
    network = getattr(policy_or_network, "network", policy_or_network)
    options = np.repeat(np.arange(len(bounds)), 10)
    network.latency.fit(device, options, np.repeat(bounds, 10), quantile=0.97)


def test_the_twins_are_the_seeds_pixel_network_padded_same_and_charged_by_depth() -> None:
    units = BUILDER.make_policy(ENV, NET, device="orin").units
    assert [op.shape for op in units[trunk_unit(0)].ops] == ["conv 6x6/2 3->128 @32x32", "pool 2x2 128ch @16x16"]
    assert units[trunk_unit(1)].ops[0].shape == "conv 6x6/2 128->256 @8x8"
    assert units[trunk_unit(2)].ops[0].shape == "conv 6x6/2 256->384 @2x2"
    assert units[trunk_unit(3)].ops[0].shape == "conv 6x6/2 384->512 @1x1"  # "same" padding: still 1 px
    assert [op.shape for op in units[head_unit(3)].ops][1:] == ["fc 522->128", "fc 128->128", "fc 128->8"]
    high = units["high_level"]
    assert high.calls == 1 and high.readbacks == 1  # its pick must reach the host before the low level runs
    assert [op.shape for op in high.ops][:5] == [
        "pool 4x4 3ch @16x16",
        "conv 6x6/2 3->64 @8x8",
        "pool 2x2 64ch @4x4",
        "conv 6x6/2 64->128 @2x2",
        "pool 2x2 128ch @1x1",
    ]
    orin = get_profile("orin")
    charged = [orin.nominal_ms({"selection": {"high_level": 1}, "base": depth_units(d)}, units) for d in range(4)]
    assert charged == sorted(charged) and charged[0] == pytest.approx(3.62, abs=0.05)
    assert charged[-1] == pytest.approx(10.65, abs=0.05)  # A.3-like selector 2.45 ms + the full low level
    fractions = BUILDER.make_policy(ENV, NET, device="orin").fractions
    assert fractions[-1] == 1.0 and list(fractions) == sorted(fractions) and fractions[0] < 0.15


def test_a_depth_runs_only_its_layers_and_its_head_and_rows_each_get_their_own() -> None:
    torch.manual_seed(0)
    low = LowLevelNetwork(ENV, RLAA).eval()
    calls: list[str] = []
    for i, layer in enumerate(low.trunk):
        layer.register_forward_hook(lambda *_, i=i: calls.append(trunk_unit(i)))
    for i, head in enumerate(low.heads):
        head.register_forward_hook(lambda *_, i=i: calls.append(head_unit(i)))
    obs = observations(5)
    with torch.no_grad():
        for d in range(4):
            calls.clear()
            low(obs[:1], d)
            assert calls == [*(trunk_unit(i) for i in range(d + 1)), head_unit(d)]
            assert set(calls) | {"overhead"} == set(depth_units(d))  # what runs is what is charged
        depth = torch.tensor([0, 3, 1, 1, 2], dtype=torch.int8)
        per_row = low(obs, depth)
        single = [low(obs[i : i + 1], int(d)) for i, d in enumerate(depth)]
        for part in range(2):
            torch.testing.assert_close(per_row[part], torch.cat([s[part] for s in single]))
        before = low(obs[:1], 1)[0]
        for module in [*low.trunk[2:], low.heads[0], low.heads[2], low.heads[3]]:
            for p in module.parameters():
                p.fill_(torch.nan)
        after = low(obs[:1], 1)[0]
    assert torch.isfinite(after).all() and torch.equal(before, after)  # skipped parts cannot matter
    with pytest.raises(ValueError, match="depth 4"):
        low(obs[:1], 4)


def test_the_pixel_network_has_the_twins_shapes_and_masks() -> None:
    torch.manual_seed(0)
    env = EnvSpec(3 * PIXEL_SIZE**2 + 2, image_size=PIXEL_SIZE)
    low = LowLevelNetwork(env, RLAA).eval()
    sizes: list[tuple[int, ...]] = []
    for layer in low.trunk:
        layer.register_forward_hook(lambda _m, _i, out: sizes.append(tuple(out.shape[1:])))
    obs = pixel_observations(3)
    with torch.no_grad():
        mean, log_std = low(obs)
        assert mean.shape == log_std.shape == (3, 4)
        assert sizes == [(128, 8, 8), (256, 2, 2), (384, 1, 1), (512, 1, 1)]  # conv halves, pool halves, 1 px stays
        units = BUILDER.make_policy(env, NET.model_copy(update={"image_size": PIXEL_SIZE}), device="orin").units
        assert units[trunk_unit(0)].ops[0].shape == "conv 6x6/2 3->128 @16x16"
        assert units[trunk_unit(1)].ops[1].shape == "pool 2x2 256ch @2x2"
        depth = torch.tensor([0, 2, 3])
        per_row = low(obs, depth)[0]
        torch.testing.assert_close(per_row, torch.cat([low(obs[i : i + 1], int(d))[0] for i, d in enumerate(depth)]))
        before = low(obs, 0)[0]
        for p in low.trunk[1:].parameters():
            p.fill_(torch.nan)
        assert torch.equal(low(obs, 0)[0], before)
    high = BUILDER.make_policy(env, NET.model_copy(update={"image_size": PIXEL_SIZE})).network.high
    assert high(obs, torch.zeros(3, 4)).shape == (3, 4) and high.extractor.out_dim == 128 + 2


def test_until_fitted_depths_are_uniform_then_the_pick_fits_the_constraint() -> None:
    torch.manual_seed(0)
    policy = BUILDER.make_policy(ENV, NET, device="xavier", seed=1)
    obs = observations(1)[0].numpy()
    assert {int(policy.act(obs, 3.0).executed["depth_option"]) for _ in range(200)} == {0, 1, 2, 3}
    assert int(policy.act(obs, math.inf).executed["depth_option"]) == 3  # no deadline: the full network
    fit_table(policy, "xavier", [4.0, 8.0, 12.0, 16.0])
    picks = {c: [int(policy.act(obs, c).executed["depth_option"]) for _ in range(100)] for c in (2.0, 9.0, 100.0)}
    assert set(picks[2.0]) == {0}  # nothing fits: the shallowest
    assert set(picks[9.0]) == {0, 1}  # the high-level policy's own draw among the depths that fit
    assert set(picks[100.0]) == {0, 1, 2, 3}
    out = policy.act(obs, 13.0, deterministic=True)
    depth = int(out.executed["depth_option"])
    assert depth <= 2 and out.trace.units["selection"] == {"high_level": 1}
    assert out.trace.units["base"] == depth_units(depth)
    assert out.trace.executed_fraction == policy.fractions[depth]
    assert policy.smallest_units() == {"selection": {"high_level": 1}, "base": depth_units(0)}
    features = depth_features(torch.tensor([[4.0, 8.0, 12.0, math.inf]]), torch.tensor([8.0]))
    assert features.tolist() == [[0.5, 1.0, 1.5, RATIO_CAP]]
    assert depth_features(torch.tensor([[4.0, math.inf]]), torch.tensor([math.inf])).tolist() == [[0.0, RATIO_CAP]]
    allowed = allowed_depths(
        torch.tensor([[4.0, 8.0], [4.0, 8.0]]), torch.tensor([2.0, 2.0]), torch.tensor([True, False])
    )
    assert allowed.tolist() == [[True, False], [True, True]]  # unfitted: every depth


def make_replay(n: int = 200) -> ReplayBuffer:
    spec = BUILDER.spec(ENV, NET)
    replay = ReplayBuffer(spec, capacity=512, seed=0)
    rows = spec.allocate(n, spec.replay)
    obs = observations(n)
    rows["obs"][:] = rows["next_obs"][:] = obs.numpy()
    rows["reward"][:] = np.linspace(0, 1, n)
    rows["depth_option"][:] = np.arange(n) % 4
    rows["constraint_ms"][:] = 12.0
    rows["selection_ms"][:] = 2.0
    rows["base_ms"][:] = 2.0 + 2.0 * rows["depth_option"]
    rows["deadline_miss"][:] = np.arange(n) % 7 == 0
    rows["device_id"][:] = device_index("orin")
    replay.add(rows)
    return replay


def test_the_latency_table_is_fitted_from_each_devices_own_rows() -> None:
    learner = RLAALearner(ENV, NET, SACConfig.preset("tiny"), RLAAConfig(latency_samples=100), seed=0)
    replay = make_replay()
    assert learner.maintain(replay, {"orin": 60}) == {} and "latency sampling orin 60/100" in learner.phase(60)
    assert learner.maintain(replay, {"orin": 200}) == {"orin_largest_bound_ms": pytest.approx(10.0)}
    table = learner.network.latency
    assert table.bound_ms[device_index("orin")].tolist() == pytest.approx([4.0, 6.0, 8.0, 10.0])
    assert not table.is_fitted("nano") and learner.phase(200) == "low + high"
    assert learner.describe()["latency_tables"]["orin"]["samples"] == 100


def test_r_high_charges_latency_per_microsecond_and_misses() -> None:
    learner = RLAALearner(ENV, NET, SACConfig.preset("tiny"), RLAAConfig(efficiency=3e-5, miss_penalty=2.0), seed=0)
    minibatch = {
        "reward": torch.tensor([1.0, 1.0]),
        "deadline_miss": torch.tensor([False, True]),
        **{c: torch.zeros(2) for c in ("encoder_ms", "adapter_ms")},
        "selection_ms": torch.tensor([2.0, 2.0]),
        "base_ms": torch.tensor([8.0, 8.0]),
    }
    assert learner.r_high(minibatch).tolist() == pytest.approx([1.0 - 0.3, 1.0 - 0.3 - 2.0])


def test_the_high_level_policy_learns_the_best_depth_that_fits() -> None:
    """A bandit: deeper pays more, but depth 4 fits only the 30 ms rows: at 12 ms depth 3 is the best."""
    torch.manual_seed(0)
    rlaa = RLAAConfig(high_lr=3e-3, high_init_alpha=0.02, high_entropy=0.0, efficiency=0.0, miss_penalty=0.0)
    learner = RLAALearner(ENV, NET, SACConfig.preset("tiny"), rlaa, seed=0)
    fit_table(learner.network, "orin", [4.0, 6.0, 8.0, 20.0])
    (high,) = [s for s in learner.schedules if s.name == "high"]
    n = 96
    depth = torch.arange(n) % 4
    minibatch = {
        "obs": observations(n),
        "next_obs": observations(n, seed=1),
        "reward": torch.tensor([0.0, 0.5, 1.0, 2.0])[depth],
        "terminated": torch.ones(n, dtype=torch.bool),
        "constraint_ms": torch.tensor([12.0, 30.0])[torch.arange(n) // 4 % 2],  # depth 3 fits every other row
        "depth_option": depth.to(torch.int8),
        "deadline_miss": torch.zeros(n, dtype=torch.bool),
        "device_id": torch.full((n,), device_index("orin"), dtype=torch.int8),
        **{c: torch.zeros(n) for c in ("encoder_ms", "selection_ms", "adapter_ms", "base_ms")},
    }
    for _ in range(60):
        info = learner.update(high, minibatch)
    assert info["mean_depth"] > 3.3 and learner.done("high") == 60  # 3 at 12 ms, 4 at 30 ms
    policy = BUILDER.make_policy(ENV, NET, device="orin")
    policy.network.load_state_dict(learner.network.state_dict())
    obs = observations(4, seed=7).numpy()
    assert [int(policy.act(o, 12.0, deterministic=True).executed["depth_option"]) for o in obs] == [2] * 4
    assert int(policy.act(obs[0], 30.0, deterministic=True).executed["depth_option"]) == 3  # now it fits


def test_every_schedule_updates_and_the_checkpoint_restores_every_part() -> None:
    torch.manual_seed(0)
    sac, rlaa = SACConfig.preset("tiny"), RLAAConfig(latency_samples=100, high_batch=32, critic_hidden=(32, 32))
    learner = RLAALearner(ENV, NET, sac, rlaa, seed=0)
    assert learner.sac.critic.weights[0].shape[-1] == 32  # the seed's own critic widths, not --sac's
    replay = make_replay()
    learner.maintain(replay, {"orin": 200})
    figures = {s.name: learner.update(s, replay.sample(s.batch_size, s.columns)) for s in learner.schedules}
    assert set(figures) == {"low", "high"} and all(np.isfinite(v) for f in figures.values() for v in f.values())
    assert learner.updates == 2 and learner.done("low") == 1

    tensors, tree = flatten_state(learner.state_dict())
    restored = RLAALearner(ENV, NET, sac, rlaa, seed=9)
    restored.load_state_dict(unflatten_state(tensors, tree))
    probe = observations(4, seed=5)
    features = torch.rand(4, 4)
    with torch.no_grad():
        assert torch.equal(restored.network.low(probe, 2)[0], learner.network.low(probe, 2)[0])
        assert torch.equal(restored.network.high(probe, features), learner.network.high(probe, features))
        extracted = learner.network.high.extractor(probe)
        assert torch.equal(restored.high_critic(extracted, features), learner.high_critic(extracted, features))
    assert torch.equal(restored.network.latency.bound_ms, learner.network.latency.bound_ms)
    assert restored.fitter.log == learner.fitter.log and restored.counts == learner.counts
    assert BUILDER.configure(type("S", (), {"rlaa": rlaa})()).identity()["critic_hidden"] == [32, 32]


def test_a_share_of_low_level_rows_trains_at_every_depth() -> None:
    learner = RLAALearner(ENV, NET, SACConfig.preset("tiny"), RLAAConfig(depth_mix=0.5), seed=0)
    ran = torch.zeros(4000, dtype=torch.int8)
    mixed = learner.mix_depths({"depth_option": ran})["depth_option"]
    assert mixed.dtype == torch.int8 and set(mixed.tolist()) == {0, 1, 2, 3}
    assert 0.33 < (mixed != ran).float().mean() < 0.42  # half redrawn, a quarter of those to the same depth
    unmixed = RLAALearner(ENV, NET, SACConfig.preset("tiny"), RLAAConfig(depth_mix=0.0), seed=0)
    assert torch.equal(unmixed.mix_depths({"depth_option": ran})["depth_option"], ran)


def test_bad_settings_name_what_to_change_and_the_paper_preset_is_the_seeds() -> None:
    with pytest.raises(ConfigError, match=r"rlaa.trunk_widths = \(128,\): give at least two"):
        RLAAConfig(trunk_widths=(128,))
    with pytest.raises(ConfigError, match="rlaa.head_hidden"):
        RLAAConfig(head_hidden=())
    with pytest.raises(ConfigError, match="unknown rlaa preset 'fast'"):
        RLAAConfig.preset("fast")
    paper = RLAAConfig.preset("paper")
    assert (paper.high_ratio, paper.high_batch, paper.high_lr, paper.high_tau) == (1.0, 60, 1e-4, 1.0)
    assert paper.efficiency == 3e-5 and paper.trunk_widths == (128, 256, 384, 512)
    assert paper.critic_hidden == (128, 128) and paper.high_hidden == (256, 256)


def test_an_episode_on_pixels_at_32_px() -> None:
    torch.manual_seed(0)
    net = NET.model_copy(update={"image_size": PIXEL_SIZE})
    tasks = ("reach-v3", "button-press-v3")
    with MultiTaskEnv(tasks, (0, 1), seed=0, max_episode_steps=6, obs="pixels", image_size=PIXEL_SIZE) as env:
        spec = EnvSpec.of_env(env)
        policy = BUILDER.make_policy(spec, net, device="nano", seed=0)
        fit_table(policy, "nano", [11.0, 27.0, 30.0, 32.0])
        rollout = Rollout(env, policy, get_profile("nano"), seed=0)
        records = [rollout.step(28.0, 0) for _ in range(6)]
    assert rollout.stats.episodes == 1 and records[-1].truncated
    assert {int(r.executed["depth_option"]) for r in records} <= {0, 1}
    assert all(r.latency.selection_ms > 0 and r.latency.base_ms > 0 for r in records)
    assert BUILDER.spec(spec, net)["obs"].dtype == "uint8"
    assert len(PROFILES) == policy.network.latency.bound_ms.shape[0]
