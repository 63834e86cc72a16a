"""The modec policy without processes: masks, selectors, distillation, adapters, acting, learning."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from modec.emulation.devices import device_index, get_profile
from modec.imitation.config import LearningPlan
from modec.learning.checkpoint import flatten_state, unflatten_state
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, get_builder
from modec.policies.modec.config import ModecConfig
from modec.policies.modec.learning import ModecLearner, mask_mix
from modec.policies.modec.networks import IterativeSelector, ModuleSelector, budgets, layer_counts, project
from modec.policies.networks import STATE_DIM, SoftModularActor
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

NET = ModularNetConfig()
ENV = EnvSpec(STATE_DIM + 10)
L, M = NET.layers, NET.modules


def observations(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, ENV.obs_dim, generator=g)
    obs[:, STATE_DIM:] = torch.nn.functional.one_hot(torch.randint(0, 10, (n,), generator=g), 10).float()
    return obs


def feasible(masks: torch.Tensor, k: torch.Tensor) -> bool:
    grid = masks.reshape(*masks.shape[:-1], L, M)
    return bool(grid.any(-1).all()) and torch.equal(masks.sum(-1), k)


def test_projected_masks_have_k_modules_and_one_per_layer_at_least() -> None:
    logits = torch.randn(200, L * M)
    for k in budgets(NET):
        assert feasible(project(logits, torch.full((200,), k), L, M), torch.full((200,), k))


def test_selectors_give_a_feasible_mask_for_every_budget() -> None:
    torch.manual_seed(0)
    obs = observations(32)
    masks = ModuleSelector(ENV, NET).masks(obs)
    ks = torch.tensor(list(budgets(NET)))
    assert masks.shape == (32, len(ks), L * M) and feasible(masks, ks.expand(32, -1))
    ims = IterativeSelector(ENV, NET)
    for k in budgets(NET):
        assert feasible(ims.greedy(obs, torch.full((32,), k)), torch.full((32,), k))


def test_pi_ims_heads_in_two_parts_equal_the_heads_on_whole_inputs() -> None:
    """heads() runs the extractor and the first layer's feature part once per observation; each
    decision's output is the head's on its whole input, and so are the gradients."""
    torch.manual_seed(4)
    ims = IterativeSelector(ENV, NET)
    obs = observations(6)
    rows = torch.tensor([0, 0, 1, 3, 3, 3, 5, 2])
    picked = torch.rand(len(rows), L * M) < 0.3
    k, left = torch.randint(L, L * M + 1, (len(rows),)), torch.randint(1, L, (len(rows),))
    split = ims.heads(ims.observe(ims.extractor(obs)), rows, picked, k, left)
    whole = torch.cat([ims.extractor(obs[rows]), ims._decision(picked, k, left)], 1)
    for name in ("actor", "q1", "q2"):
        assert torch.allclose(split[name], getattr(ims, name)(whole), atol=1e-6), name
    grads = []
    for outputs in (split["q1"], ims.q1(whole)):
        ims.zero_grad()
        outputs.square().sum().backward(retain_graph=True)
        grads.append([p.grad.clone() for p in [*ims.extractor.parameters(), *ims.q1.parameters()]])
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(*grads, strict=True))
    with pytest.raises(ValueError, match="actor, q1 and q2"):
        ims.observe(ims.extractor(obs), ("q3",))
    # greedy computes only the rows still picking: the same masks as every row through every step
    ks = torch.tensor([L, 7, L * M, 9, 12, L])
    features = ims.extractor(obs)
    naive = torch.zeros(len(obs), L * M, dtype=torch.bool)
    with torch.no_grad():
        for step in range(int(ks.max())):
            logits = ims.actor(torch.cat([features, ims._decision(naive, ks, ks - step)], 1))
            choice = torch.nn.functional.one_hot(
                logits.masked_fill(~ims.allowed(naive, ks - step), -torch.inf).argmax(-1), L * M
            ).bool()
            naive |= choice & (step < ks)[:, None]
    assert torch.equal(ims.greedy(obs, ks), naive) and feasible(naive, ks)


def test_distilled_pi_ms_agrees_with_pi_ims_and_beats_every_constant_mask() -> None:
    torch.manual_seed(3)
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(distill_lr=3e-3), seed=3)
    with torch.no_grad():  # a teacher whose choice depends strongly on the observation
        learner.ims.actor[-1].weight.mul_(20.0)
    obs = observations(96, seed=1)
    teacher = learner.teacher_masks(obs)  # (B, K, L*M)
    ks = list(budgets(NET))
    wanted = [ks.index(k) for k in range(4, 13)]
    distinct = {tuple(m.tolist()) for j in wanted for m in teacher[:, j]}
    assert len(distinct) >= 8
    assert all(len({tuple(m.tolist()) for m in teacher[:, j]}) > 1 for j in wanted)  # no k has one answer
    for _ in range(400):
        learner._distill_update(obs, teacher)  # the teacher is fixed here: its masks once
    with torch.no_grad():
        student = project(learner.network.selector(obs), torch.tensor(ks).expand(96, -1), L, M)
    for j in wanted:
        agreement = (student[:, j] == teacher[:, j]).float().mean()
        majority = teacher[:, j].float().mean(0).round().bool()  # the best constant guess per module
        constant = (teacher[:, j] == majority).float().mean()
        assert agreement >= 0.9, (ks[j], float(agreement))
        assert agreement > constant, (ks[j], float(agreement), float(constant))


def test_the_adapter_learns_a_known_latency_curve_from_samples() -> None:
    torch.manual_seed(0)
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(), seed=0)
    g = torch.Generator().manual_seed(0)
    counts = torch.randint(1, M + 1, (1000, L), generator=g).float() / M
    per_layer = torch.tensor([1.38, 0.71, 0.37, 0.20]) * M
    true_ms = 1.02 + counts @ per_layer
    charged = true_ms * torch.exp(0.04 * torch.randn(1000, generator=g))
    fit = learner.fit_adapter("orin", counts, charged)
    adapter = learner.network.adapters["orin"]
    assert bool(adapter.fitted) and fit["abs_error_ms"] < 0.4
    with torch.no_grad():
        assert (adapter(counts) - true_ms).abs().mean() < 0.2
        covered = (charged <= adapter.bound_ms(counts)).float().mean()
    assert 0.95 <= covered <= 0.99  # its bound holds for ~97% of the samples (adapter_quantile)


def full_network_rows(device: str) -> ReplayBuffer:
    """A replay of 100 rows of ``device`` that ran the whole network (11.64 ms of base each)."""
    spec = get_builder("modec").spec(ENV, NET)
    replay = ReplayBuffer(spec, capacity=500, seed=0)
    rows = spec.allocate(100, spec.replay)
    rows["module_mask"][:] = True
    rows["base_ms"][:] = 11.64
    rows["device_id"][:] = device_index(device)
    replay.add(rows)
    return replay


def test_a_device_adapter_is_fitted_from_that_devices_own_rows() -> None:
    torch.manual_seed(0)
    modec = ModecConfig(adapter_samples=64, adapter_epochs=5)
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), modec, seed=0)
    replay = full_network_rows("orin")
    assert learner.maintain(replay, {"orin": 40}) == {}  # still sampling
    assert "adapter sampling orin 40/64" in learner.phase(40)
    figures = learner.maintain(replay, {"orin": 100})
    assert set(figures) == {"orin_abs_error_ms", "orin_margin"}
    assert bool(learner.network.adapters["orin"].fitted) and not bool(learner.network.adapters["nano"].fitted)
    assert learner.maintain(replay, {"orin": 120}) == {}  # no refit before adapter_refit_every new rows


def test_a_fit_under_way_when_the_learner_stops_is_finished_not_dropped() -> None:
    torch.manual_seed(0)
    modec = ModecConfig(adapter_samples=64, adapter_epochs=200)  # far more than one 50 ms slice
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), modec, seed=0)
    replay = full_network_rows("xavier")
    assert learner.finish_fit() == {}  # nothing under way
    assert learner.maintain(replay, {"xavier": 100}, background=True) == {}  # one slice of it
    assert learner.fitting() is not None and not bool(learner.network.adapters["xavier"].fitted)
    assert learner.finish_fit(limit_s=0.0) == {} and learner.fitting() is None  # not done in time: dropped
    assert not bool(learner.network.adapters["xavier"].fitted)
    assert learner.maintain(replay, {"xavier": 100}, background=True) == {}  # due again: started again
    figures = learner.finish_fit()
    assert set(figures) == {"xavier_abs_error_ms", "xavier_margin"}
    assert bool(learner.network.adapters["xavier"].fitted) and learner.fitting() is None
    assert learner.maintain(replay, {"xavier": 100}, background=True) == {}  # fitted: not due again


def test_the_largest_budget_whose_bound_fits_runs_and_the_rest_is_really_skipped() -> None:
    torch.manual_seed(0)
    policy = get_builder("modec").make_policy(ENV, NET, device="orin", seed=0)
    adapter = policy.network.adapters["orin"]
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(adapter_epochs=30), seed=0)
    counts = torch.randint(1, M + 1, (500, L)).float() / M
    learner.fit_adapter("orin", counts, 1.0 + counts @ torch.tensor([5.5, 2.8, 1.5, 0.8]))
    adapter.load_state_dict(learner.network.adapters["orin"].state_dict())
    obs = observations(1)[0].numpy()
    chosen = [int(policy.act(obs, c).executed["module_budget"]) for c in (4.0, 6.0, 8.0, 10.0, 12.0, 50.0)]
    assert chosen == sorted(chosen) and chosen[0] == L and chosen[-1] == L * M
    out = policy.act(obs, 7.0)
    mask = torch.from_numpy(out.executed["module_mask"])
    assert out.trace.units["base"] == {
        "overhead": 1,
        "state_encoder": 1,
        "task_encoder": 1,
        "routing": 1,
        "actor_head": 1,
        **{f"module.l{i + 1}": int(n) for i, n in enumerate(mask.sum(1))},
    }
    assert out.trace.executed_fraction == pytest.approx(float(mask.float().mean()))
    # modules that did not run cannot matter: poisoned, the decision is the same
    base = policy.network.base
    x = torch.from_numpy(obs).unsqueeze(0)
    with torch.no_grad():
        before = base(x, mask)[0]
        for layer in range(L):
            base.module_weight[layer][~mask[layer]] = torch.nan
        after = base(x, mask)[0]
    assert torch.isfinite(after).all() and torch.equal(before, after)


def test_until_the_adapter_is_fitted_budgets_cover_every_utilisation() -> None:
    policy = get_builder("modec").make_policy(ENV, NET, device="xavier", seed=1)
    obs = observations(1)[0].numpy()
    chosen = {int(policy.act(obs, 10.0).executed["module_budget"]) for _ in range(300)}
    assert chosen == set(budgets(NET))
    assert int(policy.act(obs, float("inf")).executed["module_budget"]) == L * M  # no deadline: the full network


def test_the_hosts_measured_latency_falls_with_fewer_modules() -> None:
    torch.set_num_threads(1)
    base = SoftModularActor(ENV.obs_dim, ENV.action_dim, NET).eval()
    x = observations(1)
    full, small = torch.ones(L, M, dtype=torch.bool), torch.zeros(L, M, dtype=torch.bool)
    small[:, 0] = True
    host = get_profile("host")
    wall: dict[str, list[float]] = {"full": [], "small": []}
    with torch.inference_mode():
        for i in range(260):
            for name, mask in (("full", full), ("small", small)):
                start = time.perf_counter()
                base(x, mask)
                if i >= 60:  # after warm-up
                    wall[name].append((time.perf_counter() - start) * 1e3)
    from modec.emulation.devices import ExecutionTrace

    charged = {
        name: np.median(
            [host.charge(ExecutionTrace({}, {"base": w}, {}), np.random.default_rng(0)).total_ms for w in ws]
        )
        for name, ws in wall.items()
    }
    assert charged["small"] < charged["full"]


def test_every_schedule_updates_and_the_checkpoint_restores_every_part() -> None:
    torch.manual_seed(0)
    sac = SACConfig.preset("tiny")
    learner = ModecLearner(ENV, NET, sac, ModecConfig(selector_batch=32, distill_batch=8), seed=0)
    spec = get_builder("modec").spec(ENV, NET)
    replay = ReplayBuffer(spec, capacity=256, seed=0)
    rows = spec.allocate(200, spec.replay)
    obs = observations(200)
    rows["obs"][:] = obs.numpy()
    rows["next_obs"][:] = obs.numpy()
    rows["reward"][:] = np.linspace(0, 1, 200)
    masks = project(torch.randn(200, L * M), torch.randint(L, L * M + 1, (200,)), L, M)
    rows["module_mask"][:] = masks.reshape(200, L, M).numpy()
    rows["deadline_miss"][:] = np.arange(200) % 5 == 0
    replay.add(rows)
    figures = {}
    for schedule in learner.schedules:
        figures[schedule.name] = learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
    assert set(figures) == {"base", "selector", "distill"}
    assert all(np.isfinite(v) for f in figures.values() for v in f.values())
    assert learner.updates == 3 and learner.done("selector") == 1
    learner.fit_adapter("orin", layer_counts(masks, L, M), 1.0 + masks.float().sum(1))

    tensors, tree = flatten_state(learner.state_dict())
    restored = ModecLearner(ENV, NET, sac, ModecConfig(selector_batch=32, distill_batch=8), seed=9)
    restored.load_state_dict(unflatten_state(tensors, tree))
    probe = observations(4, seed=5)
    with torch.no_grad():
        assert torch.equal(restored.network.selector(probe), learner.network.selector(probe))
        assert torch.equal(restored.network.base(probe)[0], learner.network.base(probe)[0])
        assert torch.equal(restored.teacher_masks(probe), learner.teacher_masks(probe))
        counts = layer_counts(masks[:5], L, M)
        assert torch.equal(
            restored.network.adapters["orin"].bound_ms(counts), learner.network.adapters["orin"].bound_ms(counts)
        )
    assert restored.fitter.log == learner.fitter.log and restored.counts == learner.counts
    assert restored.adapter_samples["orin"]["latency_ms"].equal(learner.adapter_samples["orin"]["latency_ms"])


def test_a_share_of_base_rows_trains_under_random_masks_of_every_budget() -> None:
    learner = ModecLearner(
        ENV, NET, SACConfig.preset("tiny"), ModecConfig(base_mask_mix=0.5, base_mask_rule="random"), seed=0
    )
    executed = torch.zeros(4000, L, M, dtype=torch.bool)
    executed[:, :, 0] = True  # every row ran one module per layer
    mixed = learner._mix_masks({"module_mask": executed})["module_mask"]
    changed = (mixed != executed).flatten(1).any(1)
    assert 0.45 < changed.float().mean() < 0.55  # about half the rows (a random mask may equal the executed one)
    flat = mixed.flatten(1)
    assert feasible(flat, flat.sum(1)) and set(flat.sum(1).tolist()) == set(budgets(NET))
    assert learner._mix_masks({"module_mask": executed})["module_mask"] is not executed
    assert (
        ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(base_mask_mix=0.0), seed=0)._mix_masks(
            {"module_mask": executed}
        )["module_mask"]
        is executed
    )


def test_the_mask_mix_defaults_to_half_the_rows_under_dagger_and_none_under_sac() -> None:
    assert mask_mix(ModecConfig(), LearningPlan("dagger")) == 0.5
    assert mask_mix(ModecConfig(), LearningPlan("sac")) == mask_mix(ModecConfig(), LearningPlan("sac-bc")) == 0.0
    assert mask_mix(ModecConfig(base_mask_mix=0.2), LearningPlan("sac")) == 0.2
    assert mask_mix(ModecConfig(base_mask_mix=0.0), LearningPlan("dagger")) == 0.0
    assert ModecConfig().base_mask_rule == "sandwich" and ModecConfig.preset("paper").base_mask_mix == 0.0
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), ModecConfig(), seed=0, learning=LearningPlan("dagger"))
    assert learner.describe()["base_masks"] == "executed, 0.5 of rows by the sandwich rule"


def test_the_sandwich_rule_trains_rows_at_the_largest_smallest_and_uniform_budgets_under_pi_ms_masks() -> None:
    modec = ModecConfig(base_mask_mix=0.6, base_mask_rule="sandwich")
    learner = ModecLearner(ENV, NET, SACConfig.preset("tiny"), modec, seed=0)
    rows = 6000
    obs = torch.randn(rows, ENV.obs_dim)
    executed = torch.zeros(rows, L, M, dtype=torch.bool)
    executed[:, :, 0] = True
    executed[:, 0, 1] = True  # every row ran k = L + 1: a budget the rule's largest and smallest never draw
    mixed = learner._mix_masks({"obs": obs, "module_mask": executed})["module_mask"].flatten(1)
    k = mixed.sum(1)
    changed = (mixed != executed.flatten(1)).any(1)
    assert 0.55 < changed.float().mean() < 0.65  # the mixed share (a uniform draw may give the executed mask)
    assert feasible(mixed, k)
    # the sandwich: a third of the mixed rows at the largest budget, a third at the smallest, a third uniform
    share = 0.6 / 3
    assert abs(float((k == L * M).float().mean()) - share * (1 + 1 / len(budgets(NET)))) < 0.03
    assert abs(float((k == L).float().mean()) - share * (1 + 1 / len(budgets(NET)))) < 0.03
    # every mixed row's mask is the one pi_ms gives for its observation at that budget
    every = learner.network.selector.masks(obs[changed])
    assert torch.equal(mixed[changed], every[torch.arange(int(changed.sum())), k[changed] - L])
    assert not torch.equal(every[:, 0], every[:1, 0].expand_as(every[:, 0]))  # the masks follow the observation
