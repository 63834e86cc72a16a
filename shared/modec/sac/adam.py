"""Adam over named parameter groups, stepped by calling the fused CPU kernel directly.

``torch.optim.Adam(fused=True).step()`` spends about half its time on this CPU in Python
bookkeeping (hooks, regrouping the tensors by device and dtype, lazy state checks: 530 us of a
step against 270 us for the kernels, for SAC's actor, twin critic and temperature). The maths
is the same kernel either way, so this class keeps a real ``torch.optim.Adam`` for its state
(``state_dict`` and ``load_state_dict`` are that optimiser's, checkpoints unchanged) and steps
it by one ``torch._fused_adam_`` call per learning rate: groups that share a learning rate (all
three in every preset) share the call. Tests hold it equal to ``torch.optim.Adam(fused=True)``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import torch
from torch import Tensor


class GroupAdam:
    """Adam (PyTorch's defaults: betas 0.9, 0.999, eps 1e-8, no weight decay) over ``groups``,
    each a dict with ``name``, ``params`` and ``lr``; ``step`` skips parameters with no gradient,
    as ``torch.optim.Adam`` does. Learning rates are read when it is made and when state is
    loaded (nothing here changes them in between)."""

    def __init__(self, groups: Sequence[dict[str, Any]]) -> None:
        self.optimizer = torch.optim.Adam(groups, fused=True)
        self._bind()

    def _bind(self) -> None:
        """Create any missing state (as Adam would on its first step) and list the kernel's tensors."""
        by_lr: dict[float, tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor]]] = {}
        for group in self.optimizer.param_groups:
            params, exp_avgs, exp_avg_sqs, steps = by_lr.setdefault(float(group["lr"]), ([], [], [], []))
            for p in group["params"]:
                state = self.optimizer.state[p]
                if not state:
                    state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                params.append(p)
                exp_avgs.append(state["exp_avg"])
                exp_avg_sqs.append(state["exp_avg_sq"])
                steps.append(state["step"])
        self._calls = [(lr, *lists) for lr, lists in by_lr.items()]
        self._betas = self.optimizer.defaults["betas"]
        self._eps = self.optimizer.defaults["eps"]

    @property
    def param_groups(self) -> list[dict[str, Any]]:
        return self.optimizer.param_groups

    def zero_grad(self) -> None:
        self.optimizer.zero_grad(set_to_none=True)

    @torch.no_grad()
    def step(self) -> None:
        beta1, beta2 = self._betas
        for lr, params, exp_avgs, exp_avg_sqs, steps in self._calls:
            if any(p.grad is None for p in params):  # (rare) only those with a gradient move
                chosen = [i for i, p in enumerate(params) if p.grad is not None]
                params, exp_avgs, exp_avg_sqs, steps = (
                    [xs[i] for i in chosen] for xs in (params, exp_avgs, exp_avg_sqs, steps)
                )
                if not params:
                    continue
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(
                params,
                [p.grad for p in params if p.grad is not None],  # all of them: those without one were left out
                exp_avgs,
                exp_avg_sqs,
                [],
                steps,
                amsgrad=False,
                lr=lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=self._eps,
                maximize=False,
                grad_scale=None,
                found_inf=None,
            )

    def state_dict(self) -> dict[str, Any]:
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state)  # new state tensors: list them again
        self._bind()

    def parameters(self) -> Iterable[Tensor]:
        for group in self.optimizer.param_groups:
            yield from group["params"]
