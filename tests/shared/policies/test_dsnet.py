"""The dsnet policy without processes: slimmable widths really skipped, the twin is the network that
runs, the latency table picks the width, SAC at mixed widths, checkpoints, settings, pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from pydantic import ValidationError
from torch.utils.flop_counter import FlopCounterMode

from modec.acting.rollout import Rollout
from modec.emulation.devices import PROFILES, device_index, get_profile
from modec.envs import MultiTaskEnv
from modec.errors import ConfigError
from modec.learning.checkpoint import flatten_state, unflatten_state
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.dsnet import DSNetBuilder, DSNetConfig, DSNetLearner
from modec.policies.dsnet.networks import FULL, RATIOS, SlimLinear, SlimmableActor, slim
from modec.policies.dsnet.pixels import SlimConv2d, SlimmablePixelActor
from modec.policies.dsnet.twins import decision_units, dsnet_units, width_unit
from modec.policies.networks import STATE_DIM
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.wire.weights import load_policy_state, policy_state_bytes

ENV = EnvSpec(STATE_DIM + 10)
NET = ModularNetConfig()
SEED = DSNetConfig()  # the seed's widths
SMALL = DSNetConfig(encoder_width=16, block_widths=(16, 32), fc_widths=(32, 16, 16))
TASKS = ("reach-v3", "button-press-v3")


@pytest.fixture(autouse=True)
def _one_thread():
    """Batch-1 forwards of these sizes only contend for a second thread (the actors run one too)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def observations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, ENV.obs_dim, generator=g)
    obs[:, STATE_DIM:] = torch.nn.functional.one_hot(torch.randint(0, 10, (n,), generator=g), 10).float()
    return obs


def pixel_observations(n: int, size: int) -> torch.Tensor:
    obs = torch.randint(0, 256, (n, 3 * size * size + 2), generator=torch.Generator().manual_seed(0))
    obs[:, -2:] = torch.tensor([0, 1])
    return obs.to(torch.uint8)


def macs(fn) -> int:
    """Multiply-accumulates torch really computed (convs and matmuls) in ``fn()``."""
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        fn()
    return counter.get_total_flops() // 2


def test_each_width_runs_its_first_ceil_r_w_units_and_nothing_else() -> None:
    torch.manual_seed(0)
    actor = SlimmableActor(ENV.obs_dim, ENV.action_dim, SEED)
    widths = [layer.out_features for layer in actor.layers]
    assert widths == [256, 256, 256, 512, 512, 512, 256, 256]  # encoder, layer 1 x 2, layer 2 x 2, fc x 3
    assert [slim(w, 0) for w in (256, 512)] == [32, 64] and slim(10, 0) == 2  # ceil(r * w)
    x = observations(1)
    layers = [*actor.layers, actor.head]
    for option, ratio in enumerate(RATIOS):
        # what ran is exactly the slimmed fc layers: the MACs torch computed
        expected = sum(a * b for a, b in (layer.sizes(option) for layer in layers))
        assert macs(lambda o=option: actor(x, o)) == expected, ratio
        assert layers[3].sizes(option) == (math.ceil(ratio * 256), math.ceil(ratio * 512))
    with torch.no_grad():
        before = actor(x, 1)
        for layer in layers:  # poison every weight width 0.25 does not read
            n_in, n_out = layer.sizes(1)
            layer.weight[n_out:] = torch.nan
            layer.weight[:, n_in:] = torch.nan
            layer.bias[n_out:] = torch.nan
        for norm in actor.norms.values():
            norm.weight[[o for o in range(len(RATIOS)) if o != 1]] = torch.nan  # other widths' scales
        after = actor(x, 1)
        assert torch.isfinite(actor(x, 1)[0]).all() and not torch.isfinite(actor(x, FULL)[0]).all()
    assert all(torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_per_row_widths_give_each_rows_own_slimmed_network_with_its_gradients() -> None:
    torch.manual_seed(0)
    for actor, obs in (
        (SlimmableActor(ENV.obs_dim, ENV.action_dim, SEED), observations(40)),
        (SlimmablePixelActor(2, 4, SMALL, 16), pixel_observations(10, 16)),
    ):
        options = torch.arange(len(obs)) % len(RATIOS)
        mean, log_std = actor(obs, options.to(torch.int8))  # the replay's column dtype
        alone = [actor(obs[i : i + 1], int(options[i])) for i in range(len(obs))]
        torch.testing.assert_close(mean, torch.cat([m for m, _ in alone]), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(log_std, torch.cat([s for _, s in alone]), rtol=1e-4, atol=1e-5)
        # rows at 0.125 and 0.25 send no gradient to the units only wider networks run
        actor.zero_grad()
        narrow = options <= 1
        actor(obs[narrow], options[narrow])[0].sum().backward()
        first = actor.layers[1] if isinstance(actor, SlimmableActor) else actor.blocks[0][0]
        n_in, n_out = first.sizes(1)
        grad = first.weight.grad
        assert grad[n_out:].abs().sum() == 0 and grad[:, n_in:].abs().sum() == 0 and grad.abs().sum() > 0
        # rows that share one width take the acting path
        same = torch.full((3,), 2)
        torch.testing.assert_close(actor(obs[:3], same)[0], actor(obs[:3], 2)[0])


def test_the_pixel_twin_is_the_conv_network_that_runs_at_every_width() -> None:
    torch.manual_seed(0)
    actor = SlimmablePixelActor(2, 4, SEED, 32)
    units = dsnet_units(SEED, 32, 2, 4)
    obs = pixel_observations(1, 32)
    assert [type(m) for m in (actor.encoder, *actor.blocks[0][:2], *actor.blocks[1][:2])] == [SlimConv2d] * 5
    assert (actor.encoder.kernel_size, actor.encoder.stride, actor.encoder.out_channels) == ((6, 6), (2, 2), 256)
    assert [b[1].out_channels for b in actor.blocks] == [256, 512] and actor.fc[0].in_features == 2 + 512
    for option in range(len(RATIOS)):
        twin = sum(op.macs for op in units[width_unit(option)].ops if op.kind in ("conv", "linear"))
        assert macs(lambda o=option: actor(obs, o)) == twin
    shapes = [op.shape for op in units[width_unit(1)].ops]
    assert shapes[:5] == [
        "conv 6x6/2 3->64 @16x16",
        "conv 3x3/1 64->64 @16x16",
        "conv 3x3/1 64->64 @16x16",
        "norm 64ch @16x16",
        "pool 2x2 64ch @8x8",
    ]
    assert shapes[-5:] == ["pool 4x4 128ch @1x1", "fc 130->128", "fc 128->64", "fc 64->64", "fc 64->8"]
    with torch.no_grad():
        before = actor(obs, 0)[0]
        for conv in (actor.encoder, *(c for b in actor.blocks for c in b[:2])):
            conv.weight[slim(conv.out_channels, 0) :] = torch.nan
        assert torch.equal(actor(obs, 0)[0], before)


def test_at_64_px_the_full_width_is_2_1_gmac_and_each_width_costs_more_than_the_last() -> None:
    units = dsnet_units(SEED, 64, 10, 4)
    assert units[width_unit(FULL)].macs == pytest.approx(2.14e9, rel=0.005)
    assert units["overhead"].calls == 1 and not units["overhead"].ops
    orin = get_profile("orin")
    costs = [orin.nominal_ms(decision_units(o), units) for o in range(len(RATIOS))]
    assert costs == sorted(costs) and costs[0] == pytest.approx(2.86, abs=0.05) and costs[-1] > 150
    policy = get_builder("dsnet").make_policy(ENV, NET, device="orin")
    assert policy.smallest_units() == decision_units(0)
    assert orin.nominal_ms(policy.smallest_units(), policy.units) == pytest.approx(costs[0])


def test_widths_are_uniform_while_sampling_then_the_largest_that_fits_runs() -> None:
    torch.manual_seed(0)
    policy = get_builder("dsnet").make_policy(ENV, NET, device="xavier", seed=1)
    obs = observations(1)[0].numpy()
    drawn = [int(policy.act(obs, 12.0).executed["width_option"]) for _ in range(100)]
    assert set(drawn) == set(range(len(RATIOS))) and max(np.bincount(drawn)) < 40  # 20 expected each
    assert int(policy.act(obs, math.inf).executed["width_option"]) == FULL
    bounds = np.array([4.0, 15.0, 60.0, 130.0, 230.0])
    options = np.repeat(np.arange(5), 50)
    policy.network.latency.fit("xavier", options, bounds[options], 0.97)
    full = policy.units[width_unit(FULL)].macs
    for constraint, option in ((3.0, 0), (14.0, 0), (20.0, 1), (100.0, 2), (500.0, 4)):
        out = policy.act(obs, constraint)
        assert int(out.executed["width_option"]) == option, constraint
        assert out.trace.units == decision_units(option)
        assert out.trace.executed_fraction == pytest.approx(policy.units[width_unit(option)].macs / full)
        assert out.action.shape == (4,) and np.abs(out.action).max() < 1 and out.trace.wall_ms["base"] > 0
    assert policy.act(obs, 20.0, deterministic=True).action.tolist() == policy.act(obs, 20.0, True).action.tolist()
    with pytest.raises(ConfigError, match="unknown device"):
        get_builder("dsnet").make_policy(ENV, NET, device="tpu")


def replay_of(rows_by_device: dict[str, int], spec, latency_ms) -> ReplayBuffer:
    replay = ReplayBuffer(spec, capacity=1000, seed=0)
    for device, n in rows_by_device.items():
        rows = spec.allocate(n, spec.replay)
        obs = observations(n, seed=device_index(device))
        rows["obs"][:], rows["next_obs"][:] = obs.numpy(), obs.roll(1, 0).numpy()
        rows["reward"][:] = np.linspace(0, 1, n)
        rows["width_option"][:] = np.arange(n) % len(RATIOS)
        rows["base_ms"][:] = latency_ms[rows["width_option"]] * PROFILES[device].factor
        rows["device_id"][:] = device_index(device)
        replay.add(rows)
    return replay


def test_the_learner_fits_each_devices_table_from_its_rows_trains_and_restores_every_part() -> None:
    torch.manual_seed(0)
    builder = DSNetBuilder(DSNetConfig(latency_samples=100, latency_refit_every=0))
    sac = SACConfig.preset("tiny")
    learner = builder.make_learner(ENV, NET, sac, seed=0)
    spec = builder.spec(ENV, NET)
    assert spec["width_option"].dtype == "int8" and spec.executed_names == {"width_option"}
    replay = replay_of({"orin": 150, "nano": 60}, spec, np.array([2.9, 10.3, 39.4, 87.6, 154.9]))
    (schedule,) = learner.schedules
    assert schedule.columns[-1] == "width_option" and learner.sac.condition == "width_option"
    figures = learner.maintain(replay, {"orin": 150, "nano": 60})
    assert set(figures) == {"orin_largest_bound_ms"} and figures["orin_largest_bound_ms"] == pytest.approx(154.9)
    assert learner.phase(210) == "latency sampling nano 60/100 + sac"
    assert learner.network.latency.is_fitted("orin") and not learner.network.latency.is_fitted("nano")
    before = [p.detach().clone() for p in learner.network.parameters()]
    for _ in range(3):
        info = learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
    assert all(np.isfinite(v) for v in info.values()) and learner.updates == learner.done("sac") == 3
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.network.parameters(), strict=True))
    assert learner.describe()["latency_table"]["orin"]["samples"] == 100

    # the published weights carry the table: an actor picks widths by it
    policy = builder.make_policy(ENV, NET, device="orin")
    load_policy_state(policy.network, policy_state_bytes(learner.network))
    assert int(policy.act(observations(1)[0].numpy(), 12.0).executed["width_option"]) == 1

    tensors, tree = flatten_state(learner.state_dict())
    restored = builder.make_learner(ENV, NET, sac, seed=9)
    restored.load_state_dict(unflatten_state(tensors, tree))
    probe = observations(4, seed=5)
    with torch.no_grad():
        assert torch.equal(restored.network(probe, 2)[0], learner.network(probe, 2)[0])
        assert torch.equal(restored.network.latency.bound_ms, learner.network.latency.bound_ms)
    assert restored.fitter.log == learner.fitter.log and restored.updates == 3
    executed = {"width_option": torch.zeros(50, dtype=torch.int8)}
    assert torch.equal(restored.mix_widths(executed)["width_option"], learner.mix_widths(executed)["width_option"])


def test_a_share_of_rows_trains_at_the_sandwich_rules_widths() -> None:
    learner = DSNetLearner(ENV, 64, SACConfig.preset("tiny"), DSNetConfig(width_mix=0.5), seed=0)
    executed = torch.full((6000,), 1, dtype=torch.int8)
    mixed = learner.mix_widths({"width_option": executed})["width_option"]
    counts = torch.bincount(mixed, minlength=len(RATIOS)).float() / len(mixed)
    # half the rows mixed: a third to the largest, a third to the smallest, a third uniform
    share = 0.5 / 3
    assert counts[FULL] == pytest.approx(share + share / 5, abs=0.02)
    assert counts[0] == pytest.approx(share + share / 5, abs=0.02)
    assert counts[1] == pytest.approx(0.5 + share / 5, abs=0.02)
    assert counts[2] == pytest.approx(share / 5, abs=0.01)
    none = DSNetLearner(ENV, 64, SACConfig.preset("tiny"), DSNetConfig(width_mix=0.0), seed=0)
    assert torch.equal(none.mix_widths({"width_option": executed})["width_option"], executed.long())


def test_settings_presets_identity_and_bad_values() -> None:
    assert DSNetConfig.preset("paper").latency_samples == 1000 and DSNetConfig.preset("small") == DSNetConfig()
    assert DSNetConfig().activation == "swish" and DSNetConfig().fc_widths == (512, 256, 256)
    with pytest.raises(ConfigError, match="unknown dsnet preset"):
        DSNetConfig.preset("huge")
    with pytest.raises(ConfigError, match="dsnet.block_widths"):
        DSNetConfig(block_widths=(4, 512))
    with pytest.raises(ConfigError, match="dsnet.fc_widths"):
        DSNetConfig(fc_widths=())
    with pytest.raises(ValidationError, match="width_mix"):
        DSNetConfig(width_mix=1.5)
    builder = get_builder("dsnet").configure(type("Settings", (), {"dsnet": SMALL})())
    assert builder.identity() == {
        "encoder_width": 16,
        "block_widths": [16, 32],
        "fc_widths": [32, 16, 16],
        "activation": "swish",
    }
    relu = SlimmableActor(ENV.obs_dim, 4, DSNetConfig(activation="relu"))
    assert relu.act is torch.nn.functional.relu
    assert isinstance(relu.head, SlimLinear) and relu.head.sizes(0) == (32, 8)  # the action is never slimmed


def test_one_pixel_episode_and_a_sac_update_at_mixed_widths_on_pixels() -> None:
    torch.manual_seed(0)
    size = 32
    net = ModularNetConfig(image_size=size)
    builder = DSNetBuilder()  # the seed's widths
    with MultiTaskEnv(TASKS, (0,), seed=0, max_episode_steps=6, obs="pixels", image_size=size) as env:
        spec = EnvSpec.of_env(env)
        policy = builder.make_policy(spec, net, device="orin", seed=0)
        assert isinstance(policy.network, SlimmablePixelActor)
        rollout = Rollout(env, policy, get_profile("orin"), seed=0)
        records = [rollout.step(12.0, 0) for _ in range(6)]
    assert rollout.stats.episodes == 1 and records[-1].truncated
    assert all(r.obs.dtype == np.uint8 for r in records)
    assert {int(r.executed["width_option"]) for r in records} != {FULL}  # sampling: widths drawn
    with pytest.raises(ConfigError, match="net.image-size 32"):
        builder.make_policy(spec, ModularNetConfig(image_size=64))

    learner = DSNetBuilder(SMALL).make_learner(spec, net, SACConfig.preset("tiny").replace(batch_size=4), seed=0)
    columns = builder.spec(spec, net)
    replay = ReplayBuffer(columns, capacity=16, seed=0)
    rows = columns.allocate(8, columns.replay)
    rows["obs"][:] = rows["next_obs"][:] = pixel_observations(8, size).numpy()
    rows["width_option"][:] = np.arange(8) % len(RATIOS)
    replay.add(rows)
    (schedule,) = learner.schedules
    info = learner.update(schedule, replay.sample(4, schedule.columns))
    assert all(np.isfinite(v) for v in info.values())
