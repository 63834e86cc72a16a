"""The drnet policy without processes: topology and twins, gates and the guard, skipped branches,
latency tables, learning through the gates, the usage penalty's multiplier, checkpoints, pixels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import device_index, get_profile
from modec.envs import MultiTaskEnv
from modec.errors import ConfigError
from modec.learning.checkpoint import flatten_state, load_checkpoint, save_checkpoint, unflatten_state
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.drnet import DRNetBuilder, DRNetConfig, units_for
from modec.policies.drnet.latency import BranchLatency
from modec.policies.drnet.networks import DRNetNetwork, guard
from modec.policies.drnet.twins import cell_sizes, connections
from modec.policies.networks import STATE_DIM
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

ENV = EnvSpec(STATE_DIM + 10)
NET = ModularNetConfig()
SEED = DRNetConfig()  # the seed's shapes: what the twins are charged as
SMALL = DRNetConfig(cell_widths=(32, 64), head_hidden=(64,))  # for learning tests on this CPU
N = 10  # connections of a cell of 4 intermediate nodes


@pytest.fixture(autouse=True)
def _one_thread():
    """As the services run (--torch-threads 1): on this machine a second thread only contends."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def observations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, ENV.obs_dim, generator=g)
    obs[:, STATE_DIM:] = torch.nn.functional.one_hot(torch.randint(0, 10, (n,), generator=g), 10).float()
    return obs


def fitted_policy(config: DRNetConfig, device: str = "orin", steps: int = 150):
    """A policy whose device table was fitted from its own sampling-phase decisions, charged by ``device``."""
    torch.manual_seed(0)
    policy = DRNetBuilder(config).make_policy(ENV, NET, device=device, seed=0)
    profile, rng = get_profile(device), np.random.default_rng(0)
    counts, latency = [], []
    for obs in observations(steps).numpy():
        out = policy.act(obs, 12.0)
        counts.append(out.executed["branch_mask"].sum(-1))
        latency.append(profile.charge(out.trace, rng).total_ms)
    policy.network.latency.fit(device, np.array(counts), np.array(latency), config.latency_quantile)
    return policy


def test_a_cell_has_ten_connections_and_the_twins_are_the_seeds_shapes() -> None:
    assert connections(4) == ((0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (3, 4))
    assert cell_sizes(SEED, 64) == (8, 4) and cell_sizes(SEED, 32) == (4, 2)
    policy = get_builder("drnet").make_policy(ENV, NET, device="orin")
    units = policy.units
    # [3x3, 1, 128] at 8 x 8 and [3x3, 1, 256] at 4 x 4: 9.4 MMAC each (plus the gate's multiply)
    assert units["cell1.conv"].ops[0].shape == "conv 3x3/1 128->128 @8x8"
    assert units["cell2.conv"].ops[0].shape == "conv 3x3/1 256->256 @4x4"
    assert units["cell1.conv"].ops[0].macs == units["cell2.conv"].ops[0].macs == 9_437_184
    # the RouterNet: [3x3, 1, C], average pool, the 16-d fc, one gate per connection; a readback
    router = units["cell2.router"]
    assert [op.shape for op in router.ops][2:4] == ["fc 268->16", "fc 16->10"] and router.readbacks == 1
    orin = get_profile("orin")
    full = policy.act(np.zeros(ENV.obs_dim, dtype=np.float32), math.inf).trace
    assert full.executed_fraction == 1.0 and full.units["base"]["cell1.conv"] == full.units["base"]["cell2.conv"] == N
    full_ms, smallest_ms = orin.nominal_ms(full.units, policy.units), orin.nominal_ms(policy.smallest_units(), units)
    assert full_ms == pytest.approx(20.64, abs=0.05) and smallest_ms == pytest.approx(6.69, abs=0.05)
    assert policy.smallest_units()["base"]["cell1.conv"] == 0 and set(policy.smallest_units()["selection"]) == {
        "cell1.router",
        "cell2.router",
    }
    assert units["latency_guard"].engine == "cpu" and units["latency_guard"].calls == 0


def test_the_guard_keeps_the_most_confident_requested_branches_that_fit() -> None:
    p = torch.tensor([[0.9, 0.6, 0.2, 0.8, 0.7], [0.9, 0.6, 0.2, 0.8, 0.7], [0.9, 0.6, 0.2, 0.8, 0.7]])
    request = p > 0.5
    remaining = torch.tensor([2.5, math.inf, -1.0])
    kept = guard(p, request, remaining, torch.tensor([1.0, 1.0, 1.0]))
    assert kept[0].tolist() == [True, False, False, True, False]  # two fit: the two most confident
    assert torch.equal(kept[1], request[1]) and not kept[2].any()


def test_closed_conv_branches_are_not_computed_and_not_charged() -> None:
    policy = fitted_policy(SEED)
    obs = observations(1, seed=4)[0].numpy()
    out = policy.act(obs, 12.0)
    mask = torch.from_numpy(out.executed["branch_mask"])
    assert 0 < int(mask.sum()) < 2 * N
    assert out.trace.units["base"]["cell1.conv"] == int(mask[0].sum())
    assert out.trace.units["base"]["cell2.conv"] == int(mask[1].sum())
    assert out.trace.executed_fraction == pytest.approx(float(mask.float().mean()))
    assert out.trace.units["selection"] == {"cell1.router": 1, "cell2.router": 1}
    # conv branches that did not run cannot matter: poisoned, the decision is the same
    x = torch.from_numpy(obs).unsqueeze(0)
    network = policy.network
    with torch.no_grad():
        before = network.decide(x, 12.0, device_index("orin")).mean
        for c, cell in enumerate(network.trunk.cells):
            for e in (~mask[c]).nonzero().flatten().tolist():
                weight, bias = cell.branch(e)
                weight.fill_(torch.nan)
                bias.fill_(torch.nan)
        after = network.decide(x, 12.0, device_index("orin"))
    assert torch.isfinite(after.mean).all() and torch.equal(before, after.mean)
    assert torch.equal(after.gates, mask)


def test_the_learners_path_computes_what_the_device_ran() -> None:
    torch.manual_seed(0)
    network = DRNetNetwork(ENV, SMALL, 64).eval()
    obs = observations(6)
    gates = torch.rand(2, N) < 0.5
    with torch.no_grad():
        skipped = network(obs, gates)[0]
        rows = gates.expand(6, 2, N)
        per_row = network.route_rows(
            obs, torch.full((6,), 12.0), torch.zeros(6, dtype=torch.long), rows, torch.ones(6, dtype=torch.bool)
        )
    torch.testing.assert_close(per_row[0], skipped, rtol=1e-5, atol=1e-6)
    assert per_row[2].usage.tolist() == pytest.approx([float(gates.float().mean())] * 6)


def test_executed_branches_follow_the_constraint_once_fitted_and_cover_every_usage_while_sampling() -> None:
    sampling = get_builder("drnet").make_policy(ENV, NET, device="xavier", seed=1)
    obs = observations(1)[0].numpy()
    used = [sampling.act(obs, 12.0).executed["branch_mask"].sum(-1) for _ in range(150)]
    assert {int(u[0]) for u in used} == set(range(N + 1)) == {int(u[1]) for u in used}
    assert int(sampling.act(obs, math.inf).executed["branch_mask"].sum()) == 2 * N  # no deadline: all of it

    policy = fitted_policy(SEED, device="orin")
    table = policy.network.latency
    assert table.is_fitted("orin") and not table.is_fitted("nano")
    assert table.coef[device_index("orin"), 1:].tolist() == pytest.approx([0.70, 0.70], abs=0.05)
    orin = get_profile("orin")
    fractions = []
    for constraint in (8.0, 10.0, 12.0, 14.0, 16.0, 20.0, 30.0):
        out = policy.act(obs, constraint)
        fractions.append(out.trace.executed_fraction)
        assert orin.nominal_ms(out.trace.units, policy.units) <= constraint  # the guard made it fit
    assert fractions == sorted(fractions) and fractions[0] < 0.3 and fractions[-1] == 1.0


def test_a_devices_table_is_fitted_from_its_own_rows_once_it_has_enough() -> None:
    config = DRNetConfig(latency_samples=64)
    builder = DRNetBuilder(config)
    learner = builder.make_learner(ENV, NET, SACConfig.preset("tiny"), seed=0)
    spec = builder.spec(ENV, NET)
    replay = ReplayBuffer(spec, capacity=500, seed=0)
    rows = spec.allocate(100, spec.replay)
    g = np.random.default_rng(0)
    rows["branch_mask"][:] = g.random((100, 2, N)) < g.random((100, 1, 1))
    counts = rows["branch_mask"].sum(-1)
    rows["selection_ms"][:] = 4.3
    rows["base_ms"][:] = 2.4 + counts @ np.array([0.7, 0.5]) * np.exp(0.04 * g.normal(size=100))
    rows["device_id"][:] = device_index("nano")
    replay.add(rows)
    assert learner.maintain(replay, {"nano": 40}) == {}  # still sampling
    assert "latency sampling nano 40/64" in learner.phase(40)
    figures = learner.maintain(replay, {"nano": 100})
    assert set(figures) == {"nano_abs_error_ms", "nano_margin"} and figures["nano_abs_error_ms"] < 0.3
    table = learner.network.latency
    assert table.is_fitted("nano") and not table.is_fitted("orin")
    row = device_index("nano")
    assert table.coef[row].tolist() == pytest.approx([6.7, 0.7, 0.5], abs=0.15)
    bound = table.bound_ms(torch.from_numpy(counts[-64:]).float(), torch.full((64,), row))
    covered = (torch.from_numpy(rows["selection_ms"][-64:] + rows["base_ms"][-64:]) <= bound).float().mean()
    assert 0.9 <= float(covered) <= 1.0  # the bound holds for ~97% of its samples (latency_quantile)
    assert learner.maintain(replay, {"nano": 120}) == {}  # no refit before latency_refit_every new rows
    assert learner.describe()["latency_tables"]["nano"]["samples"] == 64


def replay_of(builder: DRNetBuilder, constraint_ms: float, rows_n: int = 128) -> ReplayBuffer:
    spec = builder.spec(ENV, NET)
    replay = ReplayBuffer(spec, capacity=256, seed=0)
    rows = spec.allocate(rows_n, spec.replay)
    obs = observations(rows_n).numpy()
    rows["obs"][:] = rows["next_obs"][:] = obs
    rows["reward"][:] = np.linspace(0, 1, rows_n)
    rows["constraint_ms"][:] = constraint_ms
    rows["branch_mask"][:] = np.random.default_rng(0).random((rows_n, 2, N)) < 0.5
    rows["device_id"][:] = device_index("orin")
    replay.add(rows)
    return replay


def orin_table(table: BranchLatency) -> None:
    """Orin's true linear costs for the seed's shapes, as a fit would find them."""
    row = device_index("orin")
    table.coef[row] = torch.tensor([6.69, 0.70, 0.70])
    table.fitted[row] = True


def test_the_actors_loss_reaches_the_routers_through_the_gates_and_not_the_trunk() -> None:
    torch.manual_seed(0)
    network = DRNetNetwork(ENV, SMALL, 64)
    orin_table(network.latency)
    obs = observations(8)
    mean, _, routes = network.route_rows(obs, torch.full((8,), 10.0), torch.zeros(8, dtype=torch.long), hold_trunk=True)
    (mean.sum() + routes.request_ms.sum()).backward()
    assert all(p.grad is None for p in network.trunk.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in network.routers[0].gate.parameters())
    assert all(p.grad is not None for p in network.head.parameters())


@pytest.mark.parametrize(("constraint_ms", "asks"), [(9.0, 2.0), (16.0, -2.0)])
def test_the_usage_loss_moves_requests_towards_the_budget_and_lambda_towards_the_target(
    constraint_ms: float, asks: float
) -> None:
    torch.manual_seed(0)
    builder = DRNetBuilder(SEED.model_copy(update={"random_gate_share": 0.0}))
    learner = builder.make_learner(ENV, NET, SACConfig.preset("tiny").replace(batch_size=16), seed=0)
    orin_table(learner.network.latency)
    routers = learner.network.routers
    for router in routers:  # routers that ask for more than fits (2) or for less (-2)
        router.budget.bias.data.add_(asks)
    replay = replay_of(builder, constraint_ms)
    (schedule,) = learner.schedules
    before = [router.budget.bias.detach().clone() for router in routers]
    figures = [learner.update(schedule, replay.sample(16, schedule.columns)) for _ in range(6)]
    assert all(np.isfinite(v) for f in figures for v in f.values())
    weights = [f["penalty_weight"] for f in figures]
    assert weights[0] == pytest.approx(19.0, rel=0.05) and all(f["usage_loss"] > 0 for f in figures)
    moved = float(sum((r.budget.bias.detach() - b).mean() for r, b in zip(routers, before, strict=True)))
    if asks > 0:  # 9 ms leave 2.3 ms for conv branches: 3 of cell 1's, and they ask for 5
        assert all(f["overshoot"] == 1.0 for f in figures)
        assert weights == sorted(weights) and weights[-1] > weights[0] and moved < 0
    else:  # 16 ms leave 9.3 ms: 13 conv branches, and they ask for fewer
        assert all(f["overshoot"] == 0.0 for f in figures)
        assert weights == sorted(weights, reverse=True) and weights[-1] < weights[0] and moved > 0
    assert learner.updates == 6 and learner.done("drnet") == 6


def test_a_fresh_router_asks_for_what_its_budget_affords() -> None:
    network = DRNetNetwork(ENV, SEED, 64)
    orin_table(network.latency)
    obs = observations(1)
    for constraint, first in ((6.0, 0), (8.0, 1), (9.0, 3), (12.0, 7), (30.0, N)):
        decision = network.decide(obs, constraint, device_index("orin"))
        assert int(decision.request[0].sum()) == first and torch.equal(decision.gates, decision.request)
        assert decision.request[0, :first].all()  # in connection order


def test_the_checkpoint_restores_every_part(tmp_path) -> None:
    torch.manual_seed(0)
    builder = DRNetBuilder(SMALL)
    sac = SACConfig.preset("tiny").replace(batch_size=16)
    learner = builder.make_learner(ENV, NET, sac, seed=0)
    orin_table(learner.network.latency)
    replay = replay_of(builder, 9.0)
    (schedule,) = learner.schedules
    for _ in range(2):
        learner.update(schedule, replay.sample(16, schedule.columns))
    tensors, tree = flatten_state(learner.state_dict())
    save_checkpoint(tmp_path, tensors, {"learner": tree})  # safetensors: no tensor saved twice
    tensors, meta = load_checkpoint(tmp_path)
    restored = builder.make_learner(ENV, NET, sac, seed=9)
    restored.load_state_dict(unflatten_state(tensors, meta["learner"]))
    probe = observations(4, seed=5)
    constraint, device = torch.full((4,), 9.0), torch.zeros(4, dtype=torch.long)
    with torch.no_grad():
        ours, theirs = (
            learner.network.route_rows(probe, constraint, device),
            restored.network.route_rows(probe, constraint, device),
        )
        assert torch.equal(ours[0], theirs[0])
        assert torch.equal(learner.critic(probe, ours[0]), restored.critic(probe, ours[0]))
        assert torch.equal(learner.critic_target(probe, ours[0]), restored.critic_target(probe, ours[0]))
    assert restored.network.latency.is_fitted("orin") and float(restored.log_penalty) == float(learner.log_penalty)
    assert restored.updates == 2
    # the critic's trunk is the published network's, also after a restore
    assert restored.critic.trunk is restored.network.trunk


def test_settings_shape_the_builder_and_bad_ones_name_the_fix() -> None:
    with pytest.raises(ConfigError, match="drnet.cell_widths"):
        DRNetConfig(cell_widths=(4, 256))
    with pytest.raises(ConfigError, match="penalty-init"):
        DRNetConfig(penalty_init=10.0, penalty_max=1.0)
    assert DRNetConfig.preset("paper").cell_widths == (128, 256) and DRNetConfig.preset("paper").router_hidden == 16
    with pytest.raises(ConfigError, match="unknown drnet preset"):
        DRNetConfig.preset("huge")
    settings = type("Settings", (), {"drnet": SMALL})()
    configured = get_builder("drnet").configure(settings)
    assert configured.identity()["cell_widths"] == [32, 64]
    spec = configured.spec(ENV, NET)
    assert [(c.name, c.dtype, c.shape) for c in spec.executed] == [
        ("branch_mask", "bool", (2, N)),
        ("branches_closed", "int16", ()),
    ]
    with pytest.raises(ConfigError, match="unknown device"):
        configured.make_policy(ENV, NET, device="tpu")
    with pytest.raises(ConfigError, match="at least 16 px"):
        configured.make_policy(EnvSpec.of_tasks("reach-v3", "pixels", 8), ModularNetConfig(image_size=8))


def test_the_pixel_network_has_the_twins_shapes_and_runs_an_episode() -> None:
    torch.manual_seed(0)
    net = ModularNetConfig(image_size=32)
    with MultiTaskEnv(("reach-v3",), (0,), seed=0, max_episode_steps=6, obs="pixels",
                      image_size=32) as env:  # fmt: skip
        spec = EnvSpec.of_env(env)
        policy = get_builder("drnet").make_policy(spec, net, device="orin", seed=0)
        network = policy.network
        obs = torch.from_numpy(env.reset()).unsqueeze(0)
        x, onehot = network.trunk.stem(obs)
        assert x.shape == (1, 64, 4, 4) and onehot.tolist() == [[1.0]]
        shapes = []
        for cell in network.trunk.cells:
            x = cell.enter(x)
            shapes.append(tuple(x.shape[1:]))
            x = cell(x, None)
        assert (
            shapes
            == [(128, 4, 4), (256, 2, 2)]
            == [(w, s, s) for w, s in zip((128, 256), cell_sizes(SEED, 32), strict=True)]
        )
        assert policy.units["cell2.conv"].ops[0].shape == "conv 3x3/1 256->256 @2x2"
        gates = torch.zeros(2, N, dtype=torch.bool)
        gates[0, :3] = gates[1, 7:] = True
        with torch.no_grad():
            skipped = network(obs, gates)[0]
            per_row = network.route_rows(obs, torch.tensor([12.0]), torch.zeros(1, dtype=torch.long), gates[None],
                                         torch.ones(1, dtype=torch.bool))[0]  # fmt: skip
            torch.testing.assert_close(skipped, per_row, rtol=1e-4, atol=1e-5)
            for c, cell in enumerate(network.trunk.cells):
                for e in (~gates[c]).nonzero().flatten().tolist():
                    cell.branch(e)[0].fill_(torch.nan)
            assert torch.equal(network(obs, gates)[0], skipped)
        policy = get_builder("drnet").make_policy(spec, net, device="orin", seed=0)
        rollout = Rollout(env, policy, get_profile("orin"), seed=0)
        records = [rollout.step(12.0, 0) for _ in range(6)]
        assert rollout.stats.episodes == 1 and records[-1].truncated
        assert all(r.executed["branch_mask"].shape == (2, N) for r in records)
        assert all(r.latency.selection_ms > 0 and r.latency.base_ms > 0 for r in records)
    # and the learner trains the conv network: critic on the conv trunk, actor through the gates
    builder = get_builder("drnet")
    learner = builder.make_learner(spec, net, SACConfig.preset("tiny").replace(batch_size=4), seed=0)
    replay = ReplayBuffer(builder.spec(spec, net), capacity=8, seed=0)
    rows = builder.spec(spec, net).allocate(8, replay.spec.replay)
    rows["obs"][:] = rows["next_obs"][:] = np.stack([r.obs for r in records] + [records[0].obs] * 2)
    rows["branch_mask"][:] = np.stack(
        [r.executed["branch_mask"] for r in records] + [records[0].executed["branch_mask"]] * 2
    )
    rows["constraint_ms"][:] = 12.0
    replay.add(rows)
    (schedule,) = learner.schedules
    trunk = [p.detach().clone() for p in learner.network.trunk.parameters()]
    info = learner.update(schedule, replay.sample(4, schedule.columns))
    assert all(np.isfinite(v) for v in info.values())
    assert any(not torch.equal(a, b) for a, b in zip(trunk, learner.network.trunk.parameters(), strict=True))


def test_state_widths_shape_the_state_network_only_and_the_twin_keeps_the_seeds() -> None:
    small = DRNetConfig.preset("small")
    assert small.state_widths == (128, 128) and small.cell_widths == (128, 256)
    state = DRNetNetwork(EnvSpec.of_tasks("seed10"), small, 64)
    assert [cell.width for cell in state.trunk.cells] == [128, 128] and state.trunk.feature_dim == 128
    pixels = DRNetNetwork(EnvSpec.of_tasks("reach-v3", "pixels", 64), small, 64)
    assert [cell.width for cell in pixels.trunk.cells] == [128, 256]
    seed_units = units_for(EnvSpec.of_tasks("seed10"), DRNetConfig(), 64)
    assert units_for(EnvSpec.of_tasks("seed10"), small, 64) == seed_units  # charged as the seed's twin
    assert small.shapes()["state_widths"] == [128, 128]
    with pytest.raises(ConfigError, match="drnet.state_widths"):
        DRNetConfig(state_widths=(128,))
