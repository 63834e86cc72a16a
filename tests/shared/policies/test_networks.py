"""Tests for modec.policies.networks.SoftModularActor."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN, STATE_DIM, SoftModularActor
from modec.topology import ModularNetConfig

N_TASKS, ACTION_DIM, BATCH = 10, 4, 8
OBS_DIM = STATE_DIM + N_TASKS
SMALL = ModularNetConfig(hidden=16, routing_hidden=16, head_hidden=(32,))


def observations(batch: int = BATCH, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(batch, STATE_DIM, generator=g)
    task = F.one_hot(torch.randint(0, N_TASKS, (batch,), generator=g), N_TASKS).float()
    return torch.cat([state, task], dim=1)


@pytest.fixture
def actor() -> SoftModularActor:
    torch.manual_seed(0)
    return SoftModularActor(OBS_DIM, ACTION_DIM, SMALL).eval()


def mask_of(rows: list[list[int]]) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.bool)


def test_output_shapes_with_the_default_config() -> None:
    torch.manual_seed(0)
    actor = SoftModularActor(OBS_DIM, ACTION_DIM)
    mean, log_std = actor(observations())
    assert mean.shape == log_std.shape == (BATCH, ACTION_DIM)
    assert mean.dtype == torch.float32 and torch.isfinite(mean).all()
    assert actor.routing[-1].out_features == 52
    # the seed's widths: encoder 64, modules 128, 128, 256, 256 (Table A.2)
    assert [tuple(w.shape) for w in actor.module_weight] == [(4, 64, 128), (4, 128, 128), (4, 128, 256), (4, 256, 256)]


@pytest.mark.parametrize(("layers", "modules", "outputs"), [(4, 4, 52), (2, 3, 12), (1, 5, 5), (3, 2, 10)])
def test_routing_outputs(layers: int, modules: int, outputs: int) -> None:
    config = ModularNetConfig(layers=layers, modules=modules, hidden=16, routing_hidden=16, head_hidden=(16,))
    assert config.routing_outputs == outputs
    actor = SoftModularActor(OBS_DIM, ACTION_DIM, config)
    assert actor.routing[-1].out_features == outputs
    mean, _ = actor(observations())
    assert mean.shape == (BATCH, ACTION_DIM)
    assert actor.full_mask().shape == (layers, modules) and actor.full_mask().all()


def test_full_mask_equals_no_mask(actor: SoftModularActor) -> None:
    obs = observations()
    mean, log_std = actor(obs)
    mean_full, log_std_full = actor(obs, actor.full_mask())
    torch.testing.assert_close(mean_full, mean, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(log_std_full, log_std, rtol=1e-5, atol=1e-6)


def test_a_masked_off_module_changes_the_output(actor: SoftModularActor) -> None:
    obs = observations()
    mask = actor.full_mask()
    mask[1, 2] = False
    assert not torch.allclose(actor(obs, mask)[0], actor(obs)[0])


@pytest.mark.parametrize(("layer", "module"), [(0, 0), (1, 2), (3, 3)])
def test_unselected_module_weights_do_not_affect_the_output(actor: SoftModularActor, layer: int, module: int) -> None:
    obs = observations()
    mask = actor.full_mask()
    mask[layer, module] = False
    before = actor(obs, mask)
    with torch.no_grad():
        actor.module_weight[layer][module].normal_(0, 100.0)
        actor.module_bias[layer][module].fill_(1e6)
    after = actor(obs, mask)
    assert torch.equal(before[0], after[0]) and torch.equal(before[1], after[1])
    # the same change to a selected module does change it (the check above can fail)
    other = (module + 1) % SMALL.modules
    with torch.no_grad():
        actor.module_weight[layer][other].normal_(0, 1.0)
    assert not torch.allclose(actor(obs, mask)[0], after[0])


def test_unselected_modules_receive_no_gradient(actor: SoftModularActor) -> None:
    mask = mask_of([[1, 0, 1, 0], [0, 1, 1, 1], [1, 1, 1, 1], [0, 0, 0, 1]])
    mean, log_std = actor(observations(), mask)
    (mean.sum() + log_std.sum()).backward()
    for layer in range(SMALL.layers):
        grad = actor.module_weight[layer].grad
        for module in range(SMALL.modules):
            norm = grad[module].abs().sum().item()
            assert (norm > 0) == bool(mask[layer, module]), (layer, module)


def test_one_module_per_layer_is_a_plain_chain(actor: SoftModularActor) -> None:
    # with one selected module per layer every renormalised routing weight is exactly 1
    chosen = [2, 0, 3, 1]
    mask = torch.zeros(SMALL.layers, SMALL.modules, dtype=torch.bool)
    mask[range(SMALL.layers), chosen] = True
    obs = observations()
    mean, log_std = actor(obs, mask)
    with torch.no_grad():
        x = F.silu(actor.state_encoder(obs[:, :STATE_DIM]))
        for layer, module in enumerate(chosen):
            x = F.silu(x @ actor.module_weight[layer][module] + actor.module_bias[layer][module])
        expected_mean, raw_log_std = actor.head(x).chunk(2, dim=-1)
    torch.testing.assert_close(mean, expected_mean, rtol=1e-5, atol=1e-6)
    expected_log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw_log_std) + 1)
    torch.testing.assert_close(log_std, expected_log_std, rtol=1e-5, atol=1e-6)


def test_routing_renormalises_over_the_selected_modules(actor: SoftModularActor) -> None:
    # two selected modules in the last layer: the output is their softmax-weighted mix, with the
    # softmax over those two final logits only
    obs = observations()
    mask = mask_of([[1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 1]])
    mean, _ = actor(obs, mask)
    with torch.no_grad():
        state, logits = actor.encode(obs)
        final = logits[:, -SMALL.modules :]
        x = state
        for layer in range(3):
            x = F.silu(x @ actor.module_weight[layer][0] + actor.module_bias[layer][0])
        outs = [F.silu(x @ actor.module_weight[3][m] + actor.module_bias[3][m]) for m in (1, 3)]
        w = torch.softmax(final[:, [1, 3]], dim=-1)
        features = w[:, :1] * outs[0] + w[:, 1:] * outs[1]
        expected, _ = actor.head(features).chunk(2, dim=-1)
    torch.testing.assert_close(mean, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("empty_layer", [0, 2, 3])
def test_a_layer_with_no_selected_module_raises(actor: SoftModularActor, empty_layer: int) -> None:
    mask = actor.full_mask()
    mask[empty_layer] = False
    with pytest.raises(ValueError, match="at least one selected module"):
        actor(observations(), mask)


@pytest.mark.parametrize("scale", [1.0, 1e3, -1e3])
def test_log_std_within_bounds(actor: SoftModularActor, scale: float) -> None:
    with torch.no_grad():
        for p in actor.head.parameters():
            p.mul_(50.0)  # push the raw log-std far into saturation
    _, log_std = actor(observations(64) * scale)
    assert (log_std >= LOG_STD_MIN).all() and (log_std <= LOG_STD_MAX).all()
    assert log_std.min() < LOG_STD_MIN + 0.5 or log_std.max() > LOG_STD_MAX - 0.5  # it saturates


def test_obs_without_a_task_one_hot_is_rejected() -> None:
    with pytest.raises(ValueError, match="obs_dim"):
        SoftModularActor(STATE_DIM, ACTION_DIM)


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError):
        ModularNetConfig(layers=0)
    with pytest.raises(ValueError):
        ModularNetConfig(hidden=4)
    with pytest.raises(ValueError):
        ModularNetConfig(unknown=1)


# --- per-row masks (the training path) -----------------------------------------------------------


def random_masks(batch: int, layers: int, modules: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    masks = torch.rand(batch, layers, modules, generator=g) < 0.5
    masks[:, :, 0] |= ~masks.any(dim=-1)  # at least one module per layer
    return masks


def test_each_row_of_a_minibatch_runs_its_own_mask(actor: SoftModularActor) -> None:
    obs = observations()
    masks = random_masks(BATCH, SMALL.layers, SMALL.modules, seed=1)
    assert len({tuple(m.flatten().tolist()) for m in masks}) > 1  # rows really differ
    mean, log_std = actor(obs, masks)
    for row in range(BATCH):  # the same as the skip path run on that row alone
        alone_mean, alone_log_std = actor(obs[row : row + 1], masks[row])
        torch.testing.assert_close(mean[row], alone_mean[0])
        torch.testing.assert_close(log_std[row], alone_log_std[0])


def test_per_row_masks_give_unselected_modules_no_gradient(actor: SoftModularActor) -> None:
    masks = torch.ones(BATCH, SMALL.layers, SMALL.modules, dtype=torch.bool)
    masks[:, 1, 2] = False  # no row selects module 2 of layer 2
    mean, log_std = actor(observations(), masks)
    (mean.sum() + log_std.sum()).backward()
    assert actor.module_weight[1].grad[2].abs().max() == 0
    assert actor.module_weight[1].grad[1].abs().max() > 0


def test_a_row_with_an_empty_layer_or_a_wrong_mask_shape_raises(actor: SoftModularActor) -> None:
    masks = torch.ones(BATCH, SMALL.layers, SMALL.modules, dtype=torch.bool)
    masks[3, 2] = False
    with pytest.raises(ValueError, match="at least one"):
        actor(observations(), masks)
    with pytest.raises(ValueError, match="shape"):
        actor(observations(), torch.ones(BATCH - 1, SMALL.layers, SMALL.modules, dtype=torch.bool))
