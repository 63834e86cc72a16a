"""The seed's pixel networks as unit catalogues: what each unit computes, for the cost model.

Table A.2's "otherwise" column, read as follows (tables in ../shared/seed-tables.md):

* state encoder [6x6, 2, C_enc] on the RGB frame (64 x 64 by default: a 32 x 32 map);
* task encoder: a fc from the task one-hot to the routing width (128);
* routing network: maxpool 2x2, [6x6, 2, 16], [6x6, 2, 128], 128-d fc, times the task embedding,
  128-d fc, 52-d fc (52 = 3 x 4 x 4 + 4 routing logits), then the softmaxes;
* modular layer l (l = 1..4): maxpool 2x2 then [3x3, 1, C_l], C = 128, 128, 256, 256. The raw
  table lists a stray "maxpool 2x2" between the routing network's 52-d fc and layer 1: it belongs
  to layer 1, because a max-pool cannot follow a fc (the 52 routing logits have no spatial
  extent) and layers 2 to 4 each begin with exactly this pool, so every modular layer is
  "maxpool 2x2, conv 3x3/1"; modules of layer l > 1 first mix the previous layer's outputs with
  their routing weights;
* actor head: the last layer's weighted mix, 256-d fc x 2, the action's mean and log-std.

At 64 px the modules see 16, 8, 4 and 2 px maps. Table A.3's selector (maxpool 4, [6x6, 2, 64],
maxpool 2, [6x6, 2, 128], avgpool to 1 x 1, 256-d fc x 2, one logit per module) is one network
invocation of its own; the device adapter is a tiny MLP that runs on the device's CPU.
"""

from __future__ import annotations

from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, conv, linear, mix, pool
from modec.topology import ModularNetConfig


def module_unit(layer: int) -> str:
    """Name of one module of modular layer ``layer`` (0-based) in a trace."""
    return f"module.l{layer + 1}"


def modular_base_units(config: ModularNetConfig, n_tasks: int, action_dim: int) -> UnitCatalog:
    """The soft-modular base network's units at ``config.image_size``."""
    size, m = config.image_size, config.modules
    encoder, enc_size = conv(size, 3, config.encoder_width, 6, 2)
    rh = config.routing_hidden
    # routing: maxpool 2, two stride-2 convs, flatten, fc, times the task embedding, fc, fc, softmax
    r_pool, s = pool(enc_size, config.encoder_width, 2)
    c_in, r_ops = config.encoder_width, [r_pool]
    for channels in config.routing_channels:
        op, s = conv(s, c_in, channels, 6, 2)
        r_ops.append(op)
        c_in = channels
    r_ops += [
        linear(c_in * s * s, rh),
        Op("mul", rh, f"routing x task {rh}"),
        linear(rh, rh),
        linear(rh, config.routing_outputs),
        Op("softmax", config.routing_outputs, f"softmax {config.routing_outputs}"),
    ]
    units = [
        Unit("overhead", calls=1),
        Unit("state_encoder", (encoder,)),
        Unit("task_encoder", (linear(n_tasks, rh),)),
        Unit("routing", tuple(r_ops)),
    ]
    c_in, s = config.encoder_width, enc_size
    for layer, width in enumerate(config.layer_widths):
        ops: list[Op] = [] if layer == 0 else [mix(m, c_in * s * s)]  # layer 1 reads the encoder
        op, s = pool(s, c_in, 2)
        ops.append(op)
        op, s = conv(s, c_in, width, 3, 1)
        ops.append(op)
        units.append(Unit(module_unit(layer), tuple(ops)))
        c_in = width
    head: list[Op] = [mix(m, c_in * s * s)]
    n_in = c_in * s * s
    for width in config.head_hidden:
        head.append(linear(n_in, width))
        n_in = width
    head.append(linear(n_in, 2 * action_dim))
    units.append(Unit("actor_head", tuple(head)))
    return catalog(units)


def full_network_units(config: ModularNetConfig) -> dict[str, dict[str, int]]:
    """Units the full base network executes for one decision (every module of every layer)."""
    base = {"overhead": 1, "state_encoder": 1, "task_encoder": 1, "routing": 1, "actor_head": 1}
    base.update({module_unit(layer): config.modules for layer in range(config.layers)})
    return {"base": base}


def selector_unit(config: ModularNetConfig, name: str = "selection_network", extra_inputs: int = 2) -> Unit:
    """Table A.3's (iterative) module selection network, one invocation: its logits are one per
    module; ``extra_inputs`` (the module budget k and the constraint) join the fc input."""
    ops: list[Op] = []
    op, s = pool(config.image_size, 3, 4)
    ops.append(op)
    op, s = conv(s, 3, 64, 6, 2)
    ops.append(op)
    op, s = pool(s, 64, 2)
    ops.append(op)
    op, s = conv(s, 64, 128, 6, 2)
    ops.append(op)
    op, s = pool(s, 128, s)  # "avgpool 5x5": to 1 x 1 whatever the input size
    ops.append(op)
    ops += [linear(128 + extra_inputs, 256), linear(256, 256), linear(256, config.layers * config.modules)]
    return Unit(name, tuple(ops), calls=1, readbacks=1)  # the mask must reach the host first


def adapter_unit(hidden: int = 32, own_call: bool = True) -> Unit:
    """The per-device adapter, a small MLP on the device's CPU: a call of its own (Table A.12's
    0.50 ms on Orin), or, run inside another CPU call (the ``cpu`` selector's), its arithmetic only."""
    ops = (linear(2, hidden), linear(hidden, hidden), linear(hidden, 1))
    return Unit("device_adapter", ops, calls=int(own_call), engine="cpu")
