"""The d2nn policy without processes: subsets, the latency table, the control nodes' choices and
what is skipped and charged, sampling, Q-learning on the shaped reward, lambda, checkpoints, pixels."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import PROFILES, device_index, get_profile
from modec.emulation.twins import full_network_units
from modec.envs import MultiTaskEnv
from modec.errors import ConfigError
from modec.learning.checkpoint import flatten_state, unflatten_state
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.d2nn import D2NNBuilder, D2NNConfig
from modec.policies.d2nn.latency import LayerLatency, nonnegative_lstsq
from modec.policies.d2nn.learning import D2NNLearner
from modec.policies.d2nn.networks import subset_index, subset_table
from modec.policies.networks import STATE_DIM
from modec.policies.pixels import PixelExtractor, PixelModularActor
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

NET = ModularNetConfig()
SMALL = ModularNetConfig(hidden=32, routing_hidden=32, head_hidden=(64,))
ENV = EnvSpec(STATE_DIM + 10)
L, M = NET.layers, NET.modules
PER_MODULE = np.array([1.38, 0.71, 0.37, 0.20])  # Orin's module costs, layers 1 to 4
FIXED = 1.02 + 2.58  # the base network's fixed part and the control nodes


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the services run (--torch-threads 1): batch-1 forwards are faster
    yield
    torch.set_num_threads(threads)


def observations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, ENV.obs_dim, generator=g)
    obs[:, STATE_DIM:] = torch.nn.functional.one_hot(torch.randint(0, 10, (n,), generator=g), 10).float()
    return obs


def random_masks(n: int, seed: int = 0) -> torch.Tensor:
    """Masks with at least one module per layer, (n, L, M)."""
    g = torch.Generator().manual_seed(seed)
    table = subset_table(M)
    return table[torch.randint(0, len(table), (n, L), generator=g)]


def fitted_policy(device: str = "orin", seed: int = 0, d2nn: D2NNConfig | None = None):
    """A policy whose device table is fitted from noisy samples of a known linear latency."""
    policy = D2NNBuilder(d2nn).make_policy(ENV, NET, device=device, seed=seed)
    rng = np.random.default_rng(0)
    counts = rng.integers(1, M + 1, (500, L))
    latency = (FIXED + counts @ PER_MODULE) * np.exp(0.04 * rng.standard_normal(500))
    policy.network.latency.fit(device, counts, latency, quantile=0.97)
    return policy


def test_every_non_empty_subset_of_a_layer_has_one_index() -> None:
    table = subset_table(M)
    assert table.shape == (2**M - 1, M) and bool(table.any(-1).all())
    assert len({tuple(row.tolist()) for row in table}) == 2**M - 1
    assert torch.equal(subset_index(table), torch.arange(2**M - 1))
    assert table[-1].all() and int(table.sum(-1).min()) == 1


def test_the_latency_table_learns_a_known_curve_and_keeps_coefficients_non_negative() -> None:
    table = LayerLatency(L, M)
    rng = np.random.default_rng(1)
    counts = rng.integers(1, M + 1, (1000, L))
    true = FIXED + counts @ PER_MODULE
    charged = true * np.exp(0.04 * rng.standard_normal(1000))
    fit = table.fit("orin", counts, charged, quantile=0.97)
    assert table.is_fitted("orin") and not table.is_fitted("nano") and table.budget("nano") is None
    np.testing.assert_allclose(table.coef_ms[device_index("orin")].numpy(), [FIXED, *PER_MODULE], atol=0.08)
    bound = table.bound_ms("orin", torch.from_numpy(counts)).numpy()
    assert 0.95 <= (charged <= bound).mean() <= 0.99  # about latency_quantile of the samples stay within
    assert fit["full_bound_ms"] == pytest.approx((FIXED + M * PER_MODULE.sum()) * (1 + fit["margin"]), rel=0.02)
    # a column whose least-squares coefficient would be negative is held at zero
    x = np.column_stack([np.ones(50), np.linspace(0, 1, 50)])
    coef = nonnegative_lstsq(x, 3.0 - 0.5 * x[:, 1])
    assert coef[1] == 0.0 and coef[0] == pytest.approx(2.75)
    with pytest.raises(ConfigError, match="unknown device"):
        table.is_fitted("tpu")


def test_nodes_choose_only_what_fits_and_what_did_not_run_is_skipped_and_not_charged() -> None:
    torch.manual_seed(0)
    policy = fitted_policy()
    latency = policy.network.latency
    obs = observations(1)[0].numpy()
    orin = get_profile("orin")
    smallest = orin.nominal_ms(policy.smallest_units(), policy.units)
    for constraint in (4.0, 7.0, 9.0, 11.0, 13.0, 20.0):
        for deterministic in (True, False):
            out = policy.act(obs, constraint, deterministic=deterministic)
            mask = torch.from_numpy(out.executed["module_mask"])
            counts = mask.sum(1)
            assert bool((counts >= 1).all()) and not out.executed["control_sampled"]
            bound = float(latency.bound_ms("orin", counts))
            if constraint >= bound_of_minimum(latency):
                assert bound <= constraint + 1e-4, (constraint, counts.tolist())
            else:
                assert counts.tolist() == [1] * L  # nothing fits: the cheapest decision
            assert out.executed["control_fit"].tolist() >= [1] * L
            # charged for exactly what ran: the control nodes once, the fixed units, the modules
            assert out.trace.units["selection"] == {"control_nodes": 1}
            assert out.trace.units["base"] == {
                "overhead": 1,
                "state_encoder": 1,
                "task_encoder": 1,
                "routing": 1,
                "actor_head": 1,
                **{f"module.l{i + 1}": int(n) for i, n in enumerate(counts)},
            }
            assert out.trace.executed_fraction == pytest.approx(float(mask.float().mean()))
    assert smallest == pytest.approx(FIXED + PER_MODULE.sum(), abs=0.05)
    # what the nodes run grows with the constraint (here their Q-values are untrained)
    mean = {c: np.mean([policy.act(obs, c).trace.executed_fraction for _ in range(30)]) for c in (4.0, 8.0, 12.0, 20.0)}
    assert mean[4.0] == 0.25 < mean[8.0] < mean[12.0] and mean[8.0] < mean[20.0], mean
    full = policy.act(obs, math.inf)
    assert full.executed["module_mask"].all() and full.trace.executed_fraction == 1.0  # no deadline
    # modules that did not run cannot matter: poisoned, the decision is the same
    mask = torch.from_numpy(policy.act(obs, 9.0, deterministic=True).executed["module_mask"])
    base = policy.network.base
    x = torch.from_numpy(obs).unsqueeze(0)
    with torch.no_grad():
        before = base(x, mask)[0]
        for layer in range(L):
            base.module_weight[layer][~mask[layer]] = torch.nan
        after = base(x, mask)[0]
        assert torch.isfinite(after).all() and torch.equal(before, after)
        assert policy.act(obs, 9.0, deterministic=True).executed["module_mask"].tolist() == mask.tolist()


def bound_of_minimum(latency: LayerLatency) -> float:
    return float(latency.bound_ms("orin", torch.ones(L)))


def test_while_the_device_samples_masks_cover_every_utilisation_and_the_nodes_still_run() -> None:
    policy = get_builder("d2nn").make_policy(ENV, SMALL, device="xavier", seed=1)
    obs = observations(1)[0].numpy()
    outs = [policy.act(obs, 10.0) for _ in range(300)]
    counts = np.array([o.executed["module_mask"].sum(1) for o in outs])
    assert all(set(counts[:, layer]) == set(range(1, M + 1)) for layer in range(L))  # every count, every layer
    assert {int(c) for c in counts.sum(1)} >= set(range(L + 2, L * M - 1))
    assert all(o.executed["control_sampled"] and o.trace.units["selection"] == {"control_nodes": 1} for o in outs)
    assert all(o.executed["control_fit"].tolist() == [M] * L for o in outs)
    with pytest.raises(ConfigError, match="unknown device"):
        get_builder("d2nn").make_policy(ENV, NET, device="tpu")


def test_the_control_nodes_are_charged_as_one_a3_invocation_beside_the_seeds_base_network() -> None:
    policy = get_builder("d2nn").make_policy(ENV, NET)
    orin = get_profile("orin")
    assert orin.nominal_ms(full_network_units(NET), policy.units) == pytest.approx(11.64, abs=0.01)
    control = orin.unit_cost_ms("control_nodes", policy.units)
    assert 2.45 < control < 2.75  # A.3's invocation and readback (2.45 ms), plus three more nodes' fc layers
    unit = policy.units["control_nodes"]
    assert unit.calls == 1 and unit.readbacks == 1 and unit.engine == "accelerator"
    assert orin.nominal_ms(policy.smallest_units(), policy.units) == pytest.approx(control + 3.68, abs=0.02)


def make_replay(learner: D2NNLearner, n: int, reward: np.ndarray, masks: torch.Tensor, **columns) -> ReplayBuffer:
    spec = get_builder("d2nn").spec(learner.env, learner.net)
    replay = ReplayBuffer(spec, capacity=max(n, 16), seed=0)
    rows = spec.allocate(n, spec.replay)
    obs = observations(n).numpy()
    rows["obs"][:] = rows["next_obs"][:] = obs
    rows["reward"][:] = reward
    rows["module_mask"][:] = masks.numpy()
    rows["executed_fraction"][:] = masks.float().mean((1, 2)).numpy()
    rows["control_fit"][:] = M
    rows["control_slack"][:] = 1.0
    for name, value in columns.items():
        rows[name][:] = value
    replay.add(rows)
    return replay


def greedy_counts(learner: D2NNLearner, obs: torch.Tensor) -> torch.Tensor:
    """Modules per layer the acting nodes would pick with everything allowed, (B, L)."""
    nodes = learner.q1
    features = nodes.features(obs)
    before = torch.zeros(len(obs), L * M)
    counts = []
    with torch.no_grad():
        for layer in range(L):
            x = nodes.inputs(features, before, torch.ones(len(obs)), torch.ones(len(obs)))
            choice = nodes.q(layer, x).argmax(-1)
            before[:, layer * M : (layer + 1) * M] = nodes.subsets[choice]
            counts.append(nodes.sizes[choice])
    return torch.stack(counts, 1)


@pytest.mark.parametrize(("rewarded", "penalty"), [("more", 0.0), ("none", 4.0)])
def test_q_learning_follows_the_shaped_reward(rewarded: str, penalty: float) -> None:
    """Paid per module, the nodes learn to run many; paid nothing and charged lambda per usage, few."""
    torch.manual_seed(0)
    d2nn = D2NNConfig(control_hidden=64, control_lr=3e-3, control_batch=128, lambda_init=penalty)
    learner = D2NNLearner(ENV, SMALL, SACConfig.preset("tiny"), d2nn, seed=0)
    masks = random_masks(512)
    reward = masks.float().mean((1, 2)).numpy() * 4.0 if rewarded == "more" else np.zeros(512)
    replay = make_replay(learner, 512, reward, masks)
    control = learner.schedules[1]
    for _ in range(150):
        info = learner.update(control, replay.sample(control.batch_size, control.columns))
    assert info["lambda"] == penalty and np.isfinite(info["q_loss"])
    counts = greedy_counts(learner, observations(64, seed=3)).float().mean()
    assert (counts > 3.0) if rewarded == "more" else (counts < 1.5), float(counts)


def test_lambda_rises_while_misses_are_frequent_and_relaxes_while_rare() -> None:
    d2nn = D2NNConfig(control_hidden=32, control_batch=32, dual_lr=1.0, dual_window=100)
    learner = D2NNLearner(ENV, SMALL, SACConfig.preset("tiny"), d2nn, seed=0)
    masks = random_masks(200)
    missed = np.arange(200) >= 100  # the latest 100 rows miss 1 in 5 ...
    missed &= np.arange(200) % 5 == 0
    sampled = np.arange(200) < 50  # ... and the sampling rows (all missing) are left out
    replay = make_replay(learner, 200, np.zeros(200), masks, deadline_miss=missed | sampled, control_sampled=sampled)
    assert learner.maintain(replay, {"orin": 200}) == {}  # no device has latency_samples rows: no fit
    assert learner.recent_miss_rate == pytest.approx(0.2)
    control = learner.schedules[1]
    for _ in range(10):
        learner.update(control, replay.sample(32, control.columns))
    assert learner.penalty == pytest.approx(10 * (0.2 - 0.05))
    calm = make_replay(learner, 200, np.zeros(200), masks)
    learner.maintain(calm, {})
    for _ in range(40):  # 0.05 less each: 30 to get back to 0, where it stays
        learner.update(control, calm.sample(32, control.columns))
    assert learner.penalty == 0.0 and learner.recent_miss_rate == 0.0
    with pytest.raises(ValueError, match="no module"):
        learner.update(control, {**calm.sample(4, control.columns), "module_mask": torch.zeros(4, L, M, dtype=bool)})


def test_each_devices_table_is_fitted_from_its_own_rows_and_refitted() -> None:
    learner = D2NNLearner(ENV, SMALL, SACConfig.preset("tiny"), D2NNConfig(latency_samples=64), seed=0)
    spec = get_builder("d2nn").spec(ENV, SMALL)
    replay = ReplayBuffer(spec, capacity=1000, seed=0)

    def add(device: str, n: int, slow: float) -> None:
        rows = spec.allocate(n, spec.replay)
        masks = random_masks(n, seed=n)
        rows["module_mask"][:] = masks.numpy()
        rows["base_ms"][:] = slow * (FIXED + masks.sum(-1).numpy() @ PER_MODULE)
        rows["device_id"][:] = device_index(device)
        rows["control_sampled"][:] = True
        replay.add(rows)

    add("orin", 40, 1.0)
    assert learner.maintain(replay, {"orin": 40}) == {}
    assert "latency sampling orin 40/64" in learner.phase(40)
    add("nano", 64, 3.0)
    add("orin", 24, 1.0)
    figures = learner.maintain(replay, {"orin": 64, "nano": 64})
    assert figures["orin_fixed_ms"] == pytest.approx(FIXED, abs=0.01)
    assert figures["nano_fixed_ms"] == pytest.approx(3 * FIXED, abs=0.03)
    assert set(figures) == {
        f"{d}_{f}" for d in ("orin", "nano") for f in ("fixed_ms", "full_bound_ms", "margin", "abs_error_ms")
    }
    assert not learner.network.latency.is_fitted("xavier")
    assert learner.maintain(replay, {"orin": 100, "nano": 64}) == {}  # no refit before latency_refit_every
    learner.fitter.refit_every = 30
    add("orin", 64, 2.0)  # orin got slower: its refit reads its latest rows
    assert learner.maintain(replay, {"orin": 128, "nano": 64})["orin_fixed_ms"] == pytest.approx(2 * FIXED, abs=0.02)
    assert learner.fitter.log["orin"]["fits"] == 2 and learner.fitter.log["nano"]["fits"] == 1
    assert "latency" not in learner.phase(128) and "base + control" in learner.phase(128)


def test_every_schedule_updates_and_the_checkpoint_restores_every_part() -> None:
    torch.manual_seed(0)
    sac = SACConfig.preset("tiny")
    d2nn = D2NNConfig(control_hidden=32, control_batch=32, lambda_init=0.3)
    learner = D2NNLearner(ENV, SMALL, sac, d2nn, seed=0)
    masks = random_masks(100)
    replay = make_replay(learner, 100, np.linspace(0, 1, 100), masks, deadline_miss=np.arange(100) % 7 == 0)
    assert [s.name for s in learner.schedules] == ["base", "control"]
    base, control = learner.schedules
    assert "module_mask" in base.columns and control.learning_starts == max(32, sac.learning_starts)
    before = [p.detach().clone() for p in learner.network.parameters()]
    figures = {s.name: learner.update(s, replay.sample(s.batch_size, s.columns)) for s in learner.schedules}
    assert all(np.isfinite(v) for f in figures.values() for v in f.values())
    changed = [not torch.equal(a, b) for a, b in zip(before, learner.network.parameters(), strict=True)]
    assert all(changed[: len(list(learner.network.base.parameters()))]) and any(changed[-4:])
    counts, latency = masks.sum(-1).numpy(), FIXED + masks.sum(-1).numpy() @ PER_MODULE
    learner.network.latency.fit("nano", counts, 3 * latency, 0.97)
    learner.maintain(replay, {})

    tensors, tree = flatten_state(learner.state_dict())
    restored = D2NNLearner(ENV, SMALL, sac, d2nn.model_copy(update={"lambda_init": 0.0}), seed=9)
    restored.load_state_dict(unflatten_state(tensors, tree))
    probe = observations(4, seed=5)
    with torch.no_grad():
        for a, b in ((restored.q1, learner.q1), (restored.q2, learner.q2), (restored.q2_target, learner.q2_target)):
            x = a.inputs(a.features(probe), torch.zeros(4, L * M), torch.zeros(4), torch.ones(4))
            assert torch.equal(a.q(2, x), b.q(2, x))
        assert torch.equal(restored.network.base(probe)[0], learner.network.base(probe)[0])
    assert restored.network.latency.budget("nano") == learner.network.latency.budget("nano")
    assert restored.penalty == learner.penalty and restored.recent_miss_rate == learner.recent_miss_rate
    assert restored.counts == learner.counts == {"base": 1, "control": 1}
    described = learner.describe()
    assert described["schedules"]["control"]["batch_size"] == 32 and "lambda" in described["r_ctrl"]


def test_the_builder_spec_identity_presets_and_bad_settings() -> None:
    builder = get_builder("d2nn").configure(type("Settings", (), {"d2nn": D2NNConfig(control_hidden=64)})())
    assert builder.identity() == {"control_hidden": 64}
    spec = builder.spec(ENV, NET)
    assert [(c.name, c.dtype, c.shape) for c in spec.executed] == [
        ("module_mask", "bool", (L, M)),
        ("control_slack", "float32", (L,)),
        ("control_fit", "int8", (L,)),
        ("control_sampled", "bool", ()),
    ]
    paper = D2NNConfig.preset("paper")
    assert (paper.control_ratio, paper.control_batch, paper.control_lr, paper.control_tau) == (1 / 300, 300, 1e-4, 1.0)
    with pytest.raises(ConfigError, match="unknown d2nn preset"):
        D2NNConfig.preset("huge")
    with pytest.raises(ConfigError, match="lambda-init"):
        D2NNConfig(lambda_init=20.0)
    with pytest.raises(ConfigError, match="--net.modules <= 8"):
        builder.make_policy(ENV, ModularNetConfig(modules=9))


# ------------------------------------------------------------------------------- pixels
PIXELS = ModularNetConfig(image_size=32)
TASKS = ("reach-v3", "button-press-v3")


@pytest.fixture(scope="module")
def pixel_env() -> Iterator[MultiTaskEnv]:
    with MultiTaskEnv(TASKS, (0, 1), seed=0, max_episode_steps=6, obs="pixels", image_size=32) as env:
        yield env


def test_on_pixels_the_nodes_are_a3_convs_the_base_the_seeds_and_an_episode_runs(pixel_env: MultiTaskEnv) -> None:
    torch.manual_seed(0)
    spec = EnvSpec.of_env(pixel_env)
    builder = get_builder("d2nn")
    policy = builder.make_policy(spec, PIXELS, device="orin", seed=0)
    assert isinstance(policy.network.base, PixelModularActor)
    assert isinstance(policy.network.control.extractor, PixelExtractor)
    rollout = Rollout(pixel_env, policy, get_profile("orin"), seed=0)
    records = [rollout.step(12.0, 0) for _ in range(6)]
    assert rollout.stats.episodes == 1 and records[-1].truncated
    assert all(r.obs.dtype == np.uint8 and r.executed["module_mask"].any(1).all() for r in records)
    assert builder.spec(spec, PIXELS)["obs"].dtype == "uint8"
    # a skipped conv module is not computed: poisoned, the action is the same
    obs = torch.from_numpy(records[0].obs).unsqueeze(0)
    mask = torch.from_numpy(records[0].executed["module_mask"])
    base = policy.network.base
    with torch.no_grad():
        before = base(obs, mask)[0]
        for layer in range(L):
            base.module_weight[layer][~mask[layer]] = torch.nan
        assert torch.equal(base(obs, mask)[0], before)

    learner = builder.make_learner(spec, PIXELS, SACConfig.preset("tiny"), seed=0)
    rows = builder.spec(spec, PIXELS).allocate(6, builder.spec(spec, PIXELS).replay)
    for i, r in enumerate(records):
        rows["obs"][i], rows["next_obs"][i], rows["module_mask"][i] = r.obs, r.next_obs, r.executed["module_mask"]
        rows["control_fit"][i], rows["control_sampled"][i] = r.executed["control_fit"], r.executed["control_sampled"]
    replay = ReplayBuffer(builder.spec(spec, PIXELS), capacity=8, seed=0)
    replay.add(rows)
    for schedule in learner.schedules:
        info = learner.update(schedule, replay.sample(4, schedule.columns))
        assert all(np.isfinite(v) for v in info.values())
    assert len(PROFILES) == learner.network.latency.coef_ms.shape[0]
