"""The numpy batch-1 forward gives the torch forward's values, and sees weights loaded later."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from modec.policies import EnvSpec, get_builder
from modec.policies.inference import SoftModularForward, tanh_gaussian_action
from modec.policies.networks import SoftModularActor
from modec.topology import ModularNetConfig
from modec.wire.weights import load_policy_state, policy_state_bytes

OBS_DIM = 39 + 10


def _network(seed: int, config: ModularNetConfig | None = None) -> SoftModularActor:
    torch.manual_seed(seed)
    network = SoftModularActor(OBS_DIM, 4, config or ModularNetConfig())
    with torch.no_grad():
        for p in network.parameters():  # larger than the initialisation: routing far from uniform
            p.normal_(0.0, 0.2)
    return network


def _obs(seed: int) -> np.ndarray:
    obs = np.random.default_rng(seed).standard_normal(OBS_DIM).astype(np.float32)
    obs[39:] = 0.0
    obs[39 + seed % 10] = 1.0
    return obs


def _torch(network: SoftModularActor, obs: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        mean, log_std = network(torch.from_numpy(obs)[None], None if mask is None else torch.from_numpy(mask))
    return mean[0].numpy(), log_std[0].numpy()


MASKS = [
    None,
    np.ones((4, 4), dtype=bool),
    np.array([[1, 0, 1, 0], [0, 0, 0, 1], [1, 1, 1, 0], [0, 1, 0, 0]], dtype=bool),
    np.eye(4, dtype=bool),
]


@pytest.mark.parametrize("mask", MASKS, ids=["full", "all-selected", "mixed", "one-per-layer"])
def test_numpy_forward_matches_torch(mask: np.ndarray | None) -> None:
    network = _network(0)
    forward = SoftModularForward(network)
    for seed in range(5):
        obs = _obs(seed)
        mean, log_std = forward(obs, mask)
        want_mean, want_log_std = _torch(network, obs, mask)
        assert mean.dtype == np.float32 and mean.shape == (4,)
        np.testing.assert_allclose(mean, want_mean, atol=1e-4, rtol=1e-4)  # float32 sums, other order
        np.testing.assert_allclose(log_std, want_log_std, atol=1e-4, rtol=1e-4)


def test_numpy_forward_matches_torch_on_other_shapes() -> None:
    config = ModularNetConfig(layers=3, modules=2, widths=(16, 24, 40), encoder_width=12, head_hidden=(32,))
    network = _network(1, config)
    forward = SoftModularForward(network)
    mask = np.array([[1, 0], [1, 1], [0, 1]], dtype=bool)
    for m in (None, mask):
        np.testing.assert_allclose(forward(_obs(3), m)[0], _torch(network, _obs(3), m)[0], atol=1e-5, rtol=1e-5)


def test_weights_loaded_into_the_network_are_seen_at_once() -> None:
    acting, trained = _network(2), _network(3)
    forward = SoftModularForward(acting)
    before = forward(_obs(0))[0].copy()
    load_policy_state(acting, policy_state_bytes(trained))  # what an actor does with new weights
    after = forward(_obs(0))[0]
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, _torch(trained, _obs(0), None)[0], atol=1e-5, rtol=1e-5)


def test_a_layer_without_modules_is_refused() -> None:
    mask = np.ones((4, 4), dtype=bool)
    mask[2] = False
    with pytest.raises(ValueError, match="at least one selected module"):
        SoftModularForward(_network(0))(_obs(0), mask)


def test_actions_are_tanh_squashed_and_deterministic_is_the_mean() -> None:
    mean = np.array([0.3, -2.0, 5.0, 0.0], dtype=np.float32)
    log_std = np.zeros(4, dtype=np.float32)
    np.testing.assert_array_equal(tanh_gaussian_action(mean, log_std, np.random.default_rng(0), True), np.tanh(mean))
    draws = np.stack([tanh_gaussian_action(mean, log_std, np.random.default_rng(i)) for i in range(2000)])
    assert draws.dtype == np.float32 and np.all(np.abs(draws) < 1.0)
    # the median of tanh(mean + noise) is tanh(mean): tanh is monotone and the noise symmetric
    np.testing.assert_allclose(np.median(draws, axis=0), np.tanh(mean), atol=0.05)


@pytest.mark.parametrize("policy", ["static", "modec"])
def test_policies_act_through_the_numpy_forward(policy: str) -> None:
    builder = get_builder(policy)
    acting = builder.make_policy(EnvSpec(OBS_DIM, 4), ModularNetConfig(), "orin", 0)
    assert acting.forward is not None
    out = acting.act(_obs(0), 12.0, deterministic=True)
    assert out.action.dtype == np.float32 and out.action.shape == (4,)
    base = acting.network if policy == "static" else acting.network.base
    mask = None if policy == "static" else out.executed["module_mask"]
    np.testing.assert_allclose(out.action, np.tanh(_torch(base, _obs(0), mask)[0]), atol=1e-5)
