"""DS-Net's pixel twin as a unit catalogue: one unit per width ratio, for the cost model.

Unit ``dsnet.w<r>`` is the whole actor at width ratio r, with the ops of
:class:`modec.policies.dsnet.pixels.SlimmablePixelActor` at that width (every conv with
``ceil(r * c_in)`` input and ``ceil(r * c_out)`` output channels, every fc likewise), at
``net.image_size`` whichever observation runs on the host; ``overhead`` is the one network
invocation (calls = 1). A decision is ``overhead`` plus exactly one width unit, in component
"base". The normalisation is charged as an elementwise op of two passes (statistics, then scale
and shift) over the map; activations are fused into the op before them, as in the other twins.
At 64 px the full width computes 2.14 GMAC with the twins' padded convs (32 x 32 maps in layer 1,
16 x 16 in layer 2); an unpadded 6x6/2 encoder would leave 30 x 30 and 15 x 15 maps and 1.88 GMAC,
the issue's "about 1.9". On Orin the widths cost 2.9 / 10.3 / 39 / 88 / 155 ms.
"""

from __future__ import annotations

from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, conv, linear, pool
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.dsnet.networks import RATIOS, slim


def width_unit(option: int) -> str:
    """Name of the unit of width option ``option`` in a trace: ``dsnet.w0.125`` .. ``dsnet.w1``."""
    return f"dsnet.w{RATIOS[option]:g}"


def width_ops(config: DSNetConfig, image_size: int, n_tasks: int, action_dim: int, option: int) -> tuple[Op, ...]:
    """The ops of the pixel actor at width option ``option``, in the order they run."""
    enc = slim(config.encoder_width, option)
    op, s = conv(image_size, 3, enc, 6, 2)
    ops, c_in = [op], enc
    for width in config.block_widths:
        c = slim(width, option)
        first, s = conv(s, c_in, c, 3, 1)
        second, s = conv(s, c, c, 3, 1)
        norm = Op("mul", 2 * c * s * s, f"norm {c}ch @{s}x{s}")
        maxpool, s = pool(s, c, 2)
        ops += [first, second, norm, maxpool]
        c_in = c
    avgpool, s = pool(s, c_in, s)  # to 1 x 1 whatever the map
    ops.append(avgpool)
    n_in = n_tasks + c_in
    for width in config.fc_widths:
        out = slim(width, option)
        ops.append(linear(n_in, out))
        n_in = out
    ops.append(linear(n_in, 2 * action_dim))
    return tuple(ops)


def dsnet_units(config: DSNetConfig, image_size: int, n_tasks: int, action_dim: int) -> UnitCatalog:
    """``overhead`` and one unit per width ratio, cheapest first."""
    widths = [Unit(width_unit(o), width_ops(config, image_size, n_tasks, action_dim, o)) for o in range(len(RATIOS))]
    return catalog([Unit("overhead", calls=1), *widths])


def decision_units(option: int) -> dict[str, dict[str, int]]:
    """What one decision at width option ``option`` executes, per latency component."""
    return {"base": {"overhead": 1, width_unit(option): 1}}


__all__ = ["decision_units", "dsnet_units", "width_ops", "width_unit"]
