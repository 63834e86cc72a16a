"""The behaviour-cloning loss and the DAgger regression step, for any acting network whose head
gives a tanh-Gaussian's pre-tanh mean."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch
from torch import Tensor, nn

EXPERT_LIMIT = 1.0 - 1e-6  # tanh never reaches +-1: the expert's saturated actions are aimed just inside


def bc_loss(mean: Tensor, expert_action: Tensor, distance: str = "l2") -> Tensor:
    """Distance of the policy's action ``tanh(mean)`` from the expert's, summed over the action's
    dimensions, averaged over rows (and over any leading execution dims of ``mean``): squared
    (``l2``) or absolute (``l1``, whose gradient does not fade as the action nears the label)."""
    target = expert_action.clamp(-EXPERT_LIMIT, EXPERT_LIMIT)
    error = torch.tanh(mean) - target
    if distance == "l1":
        return error.abs().sum(-1).mean()
    if distance != "l2":
        raise ValueError(f"distance must be l1 or l2, got {distance!r}")
    return error.square().sum(-1).mean()


class Regression:
    """DAgger's update: Adam on ``parameters``, minimising :func:`bc_loss` of the means that
    ``means(minibatch)`` computes (the acting network under each row's own execution)."""

    def __init__(self, parameters: Iterable[nn.Parameter], lr: float, distance: str = "l2") -> None:
        self.distance = distance
        self.parameters = [p for p in parameters if p.requires_grad]
        self.optimizer = torch.optim.Adam(self.parameters, lr=lr, fused=True)

    def update(
        self, minibatch: dict[str, Tensor], means: Callable[[dict[str, Tensor]], Tensor], lr: float | None = None
    ) -> dict[str, float]:
        """One Adam step (at ``lr`` when given, else the optimiser's own) on the minibatch's BC loss."""
        if lr is not None:
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        loss = bc_loss(means(minibatch), minibatch["expert_action"], self.distance)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return {"bc_loss": loss.item()}

    def state_dict(self) -> dict[str, object]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.optimizer.load_state_dict(state["optimizer"])  # type: ignore[arg-type]


__all__ = ["EXPERT_LIMIT", "Regression", "bc_loss"]
