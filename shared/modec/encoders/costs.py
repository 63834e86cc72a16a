"""What a frozen encoder costs on a device, charged by the cost model from its shape.

:func:`encoder_unit` runs the encoder once on a blank frame with hooks on its layers and turns
every convolution, linear layer and pooling it executed into an :class:`modec.emulation.costs.Op` with its
multiply-accumulates (from the shapes it really computed), as one unit of the ``encoder``
latency component: a device's :class:`modec.emulation.costs.CostModel` prices it like any policy's units
(launch time per op, time per MAC, the invocation overhead). Activations and batch norms are
taken as fused into the layer before them, as an inference engine does; a residual addition is
not charged.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from modec.emulation.costs import Op, Unit

ENCODER_UNIT = "encoder"


def _op(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> Op | None:
    out = output[0]  # batch 1
    if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
        c_in = module.in_channels // module.groups
        kh, kw = module.kernel_size
        if isinstance(module, nn.ConvTranspose2d):  # every input pixel scatters a kernel
            macs = inputs[0][0].numel() * module.out_channels * kh * kw // module.groups
        else:
            macs = out.numel() * c_in * kh * kw
        return Op(
            "conv",
            int(macs),
            f"conv {kh}x{kw}/{module.stride[0]} {module.in_channels}->{module.out_channels} @{out.shape[-1]}",
        )
    if isinstance(module, nn.Linear):
        return Op("linear", module.in_features * module.out_features, f"fc {module.in_features}->{module.out_features}")
    if isinstance(module, nn.MaxPool2d | nn.AvgPool2d | nn.AdaptiveAvgPool2d):
        return Op("pool", 0, f"pool @{out.shape[-1]}")
    return None


@torch.no_grad()
def trace(model: Any, image_size: int) -> tuple[list[Op], list[nn.Module]]:
    """The ops of one ``model.encode`` of a blank frame, in order, and the layers that ran."""
    ops: list[Op] = []
    ran: list[nn.Module] = []

    def hook(module: nn.Module, inputs: tuple[torch.Tensor, ...], output: torch.Tensor) -> None:
        ran.append(module)
        op = _op(module, inputs, output)
        if op is not None:
            ops.append(op)

    handles = [m.register_forward_hook(hook) for m in model.modules() if not list(m.children())]
    was_training = model.training
    model.eval()
    try:
        model.encode(torch.zeros(1, 3, image_size, image_size))
    finally:
        for handle in handles:
            handle.remove()
        model.train(was_training)
    return ops, ran


def encoder_unit(model: Any, image_size: int) -> Unit:
    """The encoder as one accelerator unit: one invocation, its ops."""
    ops, _ = trace(model, image_size)
    return Unit(ENCODER_UNIT, tuple(ops), calls=1)


def on_device_parameters(model: Any, image_size: int) -> int:
    """Parameters of what an actor runs: the layers ``encode`` executes (plus a model's own
    ``ON_DEVICE_PARAMETERS``, e.g. the AAE's cluster heads)."""
    _, ran = trace(model, image_size)
    seen: set[int] = set()
    count = 0
    for module in ran:
        for p in module.parameters(recurse=False):
            if id(p) not in seen:
                seen.add(id(p))
                count += p.numel()
    for name in getattr(model, "ON_DEVICE_PARAMETERS", ()):
        count += getattr(model, name).numel()
    return count
