"""GroupAdam steps exactly as torch.optim.Adam(fused=True) does, and round-trips its state."""

import copy

import torch

from modec.sac.adam import GroupAdam


def _params(seed: int) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(seed)
    return [torch.nn.Parameter(torch.randn(shape, generator=g)) for shape in ((5, 3), (3,), (4, 4), ())]


def _groups(params: list[torch.nn.Parameter], lrs: tuple[float, float]) -> list[dict]:
    return [
        {"name": "a", "params": params[:2], "lr": lrs[0]},
        {"name": "b", "params": params[2:], "lr": lrs[1]},
    ]


def _grads(params: list[torch.nn.Parameter], step: int, skip: int | None = None) -> None:
    g = torch.Generator().manual_seed(100 + step)
    for i, p in enumerate(params):
        p.grad = None if i == skip else torch.randn(p.shape, generator=g)


def test_steps_equal_torch_fused_adam_with_shared_and_separate_learning_rates():
    for lrs in ((1e-3, 1e-3), (1e-3, 3e-2)):
        ours, theirs = _params(0), _params(0)
        mine = GroupAdam(_groups(ours, lrs))
        reference = torch.optim.Adam(_groups(theirs, lrs), fused=True)
        for step in range(6):
            skip = 1 if step == 3 else None  # a parameter with no gradient does not move
            _grads(ours, step, skip)
            _grads(theirs, step, skip)
            mine.step()
            reference.step()
            for a, b in zip(ours, theirs, strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert mine.state_dict()["state"][1]["step"] == 5  # the skipped step was not counted


def test_state_dict_round_trip_continues_identically():
    params, lrs = _params(1), (1e-2, 1e-3)
    mine = GroupAdam(_groups(params, lrs))
    for step in range(3):
        _grads(params, step)
        mine.step()
    saved = copy.deepcopy(mine.state_dict())  # as a checkpoint file would: no shared tensors
    clone = [torch.nn.Parameter(p.detach().clone()) for p in params]
    restored = GroupAdam(_groups(clone, lrs))
    restored.load_state_dict(saved)
    for step in range(3, 5):
        _grads(params, step)
        _grads(clone, step)
        mine.step()
        restored.step()
    for a, b in zip(params, clone, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
