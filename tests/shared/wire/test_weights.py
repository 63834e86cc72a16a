"""Weights on the wire: safetensors round trips, mismatches named, version order, the actor's applier."""

from __future__ import annotations

import pickle

import pytest
import safetensors.torch
import torch
from conftest import TinyActor
from torch import nn

from modec.errors import ConfigError
from modec.wire.models import Weights
from modec.wire.weights import WeightsApplier, load_policy_state, order, policy_state_bytes

OBS_DIM, ACTION_DIM = 5, 2


def weights(network: nn.Module, version: int, started_at: float = 100.0) -> Weights:
    return Weights(
        learner_started_at=started_at,
        version=version,
        learner_step=version * 10,
        policy="static",
        published_at=started_at + version,
        tensors=policy_state_bytes(network),
    )


def test_policy_state_bytes_round_trip():
    torch.manual_seed(0)
    source, target = TinyActor(OBS_DIM, ACTION_DIM), TinyActor(OBS_DIM, ACTION_DIM)
    load_policy_state(target, policy_state_bytes(source))
    obs = torch.randn(4, OBS_DIM)
    for a, b in zip(source(obs), target(obs), strict=True):
        assert torch.equal(a, b)


def test_load_policy_state_names_the_first_mismatch():
    actor = TinyActor(OBS_DIM, ACTION_DIM)
    with pytest.raises(ValueError, match="'trunk.0.weight'.*\\[16, 5\\].*\\[32, 5\\]"):
        load_policy_state(actor, policy_state_bytes(TinyActor(OBS_DIM, ACTION_DIM, hidden=16)))
    with pytest.raises(ValueError, match="float64"):
        load_policy_state(actor, policy_state_bytes(TinyActor(OBS_DIM, ACTION_DIM).double()))
    bigger = TinyActor(OBS_DIM, ACTION_DIM)
    bigger.extra = nn.Linear(2, 2)
    with pytest.raises(ValueError, match="'extra.bias', which the actor does not"):
        load_policy_state(actor, policy_state_bytes(bigger))
    with pytest.raises(ValueError, match="lack 'extra.weight'"):
        load_policy_state(bigger, policy_state_bytes(actor))


def test_load_policy_state_never_unpickles():
    actor = TinyActor(OBS_DIM, ACTION_DIM)
    before = [p.detach().clone() for p in actor.parameters()]
    for data in (b"garbage", pickle.dumps(actor.state_dict())):
        with pytest.raises(ValueError, match="safetensors"):
            load_policy_state(actor, data)
    assert all(torch.equal(a, b) for a, b in zip(before, actor.parameters(), strict=True))


def test_versions_order_within_a_learner_and_a_restarted_learner_outranks() -> None:
    net = TinyActor(OBS_DIM, ACTION_DIM)
    assert order(weights(net, 3)) > order(weights(net, 2))
    assert order(weights(net, 0, started_at=200.0)) > order(weights(net, 99, started_at=100.0))


def test_applier_takes_the_newest_newer_version_only() -> None:
    torch.manual_seed(0)
    actor = TinyActor(OBS_DIM, ACTION_DIM)
    applier = WeightsApplier(actor)
    assert applier.version == -1
    sources = {v: TinyActor(OBS_DIM, ACTION_DIM) for v in (1, 2, 3)}
    applied = applier.offer([weights(sources[2], 2), weights(sources[1], 1), None])
    assert applied is not None and applied.version == 2 and applier.version == 2
    assert torch.equal(actor.mean.weight, sources[2].mean.weight)
    assert applier.rejected == 1  # the undecodable one
    # an older version arriving late is ignored, and so is the same version again
    assert applier.offer([weights(sources[1], 1), weights(sources[2], 2)]) is None
    assert torch.equal(actor.mean.weight, sources[2].mean.weight)
    assert applier.applied == 1
    # a restarted learner's version 0 outranks the old learner's version 3
    restarted = TinyActor(OBS_DIM, ACTION_DIM)
    assert applier.offer([weights(sources[3], 3), weights(restarted, 0, started_at=500.0)]).version == 0
    assert torch.equal(actor.mean.weight, restarted.mean.weight)
    assert applier.order == (500.0, 0)


def test_weights_that_do_not_load_do_not_hide_a_valid_version_that_came_with_them() -> None:
    """Found by modec fuzz: a burst's newest message holding NaN left the valid one beside it
    superseded, and the actor on its old version."""
    torch.manual_seed(0)
    actor = TinyActor(OBS_DIM, ACTION_DIM)
    applier = WeightsApplier(actor)
    broken = TinyActor(OBS_DIM, ACTION_DIM)
    with torch.no_grad():
        broken.mean.bias[0] = float("nan")
    valid, older = TinyActor(OBS_DIM, ACTION_DIM), TinyActor(OBS_DIM, ACTION_DIM)
    burst = [weights(older, 1), weights(broken, 0, started_at=150.0), weights(valid, 3), None]
    applied = applier.offer(burst)
    assert applied is not None and applied.version == 3 and applier.order == (100.0, 3)
    assert torch.equal(actor.mean.weight, valid.mean.weight)
    # each counted once: the undecodable and the NaN one rejected, the older one superseded
    assert (applier.rejected, applier.superseded, applier.applied) == (2, 1, 1)
    assert applier.offer([weights(broken, 4)]) is None and applier.version == 3  # alone, it changes nothing


def test_applier_counts_weights_that_do_not_fit_and_stops_on_a_first_mismatch() -> None:
    applier = WeightsApplier(TinyActor(OBS_DIM, ACTION_DIM))
    other = weights(TinyActor(OBS_DIM, ACTION_DIM, hidden=16), 1)
    with pytest.raises(ConfigError, match="same --tasks, --policy and --net"):
        applier.load(other, first=True)
    assert applier.offer([other]) is None
    assert applier.rejected == 1 and applier.version == -1


def test_weights_of_a_learner_started_in_the_future_are_dropped() -> None:
    """Found by modec fuzz: a forged far-future start would outrank every real version for ever."""
    import time

    from modec.wire.models import Weights
    from modec.wire.weights import WeightsApplier, policy_state_bytes

    network = torch.nn.Linear(2, 2)
    applier = WeightsApplier(network)

    def weights(started_at: float, version: int) -> Weights:
        return Weights(
            learner_started_at=started_at,
            version=version,
            learner_step=0,
            policy="static",
            published_at=time.time(),
            tensors=policy_state_bytes(network),
        )

    assert applier.offer([weights(time.time() + 10**6, 1)]) is None and applier.rejected == 1
    assert not applier.load(weights(time.time() + 10**6, 1), first=True)
    real = weights(time.time(), 5)
    assert applier.offer([real]) is real and applier.version == 5


def test_a_buffer_may_hold_infinity_but_nothing_may_hold_nan() -> None:
    """An unbounded latency is inf in DS-Net's and RL-AA's acting networks; NaN is never right."""
    import safetensors.torch

    from modec.wire.weights import load_policy_state

    network = torch.nn.Linear(2, 2)
    network.register_buffer("bound_ms", torch.tensor([1.0, float("inf")]))
    state = {k: v.clone() for k, v in network.state_dict().items()}
    load_policy_state(network, safetensors.torch.save(state))  # inf in the buffer: fine
    for name, value in (("bound_ms", float("nan")), ("weight", float("inf"))):
        bad = {k: v.clone() for k, v in state.items()}
        bad[name].view(-1)[0] = value
        with pytest.raises(ValueError, match=name):
            load_policy_state(network, safetensors.torch.save(bad))


def _soft_modular(seed: int):
    from modec.policies.networks import SoftModularActor
    from modec.topology import ModularNetConfig

    torch.manual_seed(seed)
    network = SoftModularActor(49, 4, ModularNetConfig())
    with torch.no_grad():
        for p in network.parameters():  # larger than at initialisation, as after training
            p.normal_(0.0, 0.1)
    return network


def test_half_precision_weights_halve_the_bytes_and_keep_actions_within_1e_2():
    source, target = _soft_modular(0), _soft_modular(1)
    half, full = policy_state_bytes(source, "float16"), policy_state_bytes(source)
    assert len(half) < 0.55 * len(full)
    load_policy_state(target, half)
    assert all(p.dtype == torch.float32 for p in target.parameters())  # widened on the actor
    obs = torch.randn(256, 49, generator=torch.Generator().manual_seed(2))
    obs[:, 39:] = torch.nn.functional.one_hot(torch.arange(256) % 10, 10).float()
    with torch.no_grad():
        want, got = torch.tanh(source(obs)[0]), torch.tanh(target(obs)[0])
    difference = (want - got).abs().max().item()
    assert 0.0 < difference < 1e-2  # lossy, but the actions stay within 1e-2 of float32's


def test_half_precision_keeps_a_parameter_it_cannot_hold_and_every_buffer_exact():
    network = TinyActor(OBS_DIM, ACTION_DIM)
    with torch.no_grad():
        next(network.parameters()).fill_(1e5)  # beyond float16's 65504
    network.register_buffer("bound_ms", torch.tensor([1.2345678, float("inf")]))
    loaded = safetensors.torch.load(policy_state_bytes(network, "float16"))
    first = next(name for name, _ in network.named_parameters())
    assert loaded[first].dtype == torch.float32 and loaded["bound_ms"].dtype == torch.float32
    assert torch.equal(loaded["bound_ms"], network.bound_ms)
    assert all(t.dtype == torch.float16 for n, t in loaded.items() if n not in (first, "bound_ms"))
    with pytest.raises(ValueError, match="float16"):
        policy_state_bytes(network, "bfloat16")
