"""DRNet's pixel network as a unit catalogue: what each unit computes, for the cost model.

Table A.5's cells, read as follows (the convolutions are padded "same", :mod:`modec.emulation.costs`):

* ``stem`` (not in the seed, which starts at cell 1's 128 channels): [6x6, 2, 64] on the RGB frame
  (MoDeC's state encoder), then maxpool 4x4: 64 px become an 8 x 8 map, so that a [3x3, 1, 128]
  branch costs what one of MoDeC's layer-2 modules does and cell 2's [3x3, 1, 256] ones at 4 x 4
  the same again (9.4 MMAC each at 64 px); at the frame's own resolution one branch would cost more
  than the whole of MoDeC's base network;
* ``cell<c>.input``, the input node: for cell 2 a maxpool 2x2 first, then a 1x1 conv to the cell's
  width (DARTS' preprocessing of a cell's input: how cell 1 reaches 128 channels and cell 2 256);
* ``cell<c>.conv``, one conv branch of one connection: [3x3, 1, C], times its routing weight;
* ``cell<c>.nodes``: node j sums what reaches it over its j connections and averages; the cell's
  output is the mean of its intermediate nodes (skips are identities: they cost only these sums);
* ``cell<c>.router``, the RouterNet (component ``selection``): [3x3, 1, C] on the input node,
  average pool to 1 x 1, the 16-d fc over those C features, the two budget features and the task
  one-hot, then one logit per connection, plus a fc from the budget features straight to the
  logits. The gates must be back on the host before the cell's branches can be launched, so each
  router pays one readback;
* ``actor_head``: the last cell's map flattened with the task one-hot, 256-d fc x 2, the action's
  mean and log-std;
* ``latency_guard`` (component ``adapter``): the device's latency model applied to the request, a
  dot product of (cells + 1) numbers in the host code that handles the router's readback: no call
  of its own, next to nothing to compute.
"""

from __future__ import annotations

from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, conv, linear, mix, pool
from modec.errors import ConfigError
from modec.policies.drnet.config import DRNetConfig

BUDGET_FEATURES = 2  # what a router knows of the constraint: see modec.policies.drnet.networks.budget_features
STEM_POOL = 4


def connections(nodes: int) -> tuple[tuple[int, int], ...]:
    """Every connection of a cell as (source, target): node j (1..nodes) reads node 0 (the input
    node) and every intermediate node before it; 10 connections for 4 nodes. Ordered by source,
    then target: (0, 1), (0, 2), .., (0, nodes), (1, 2), .. (the columns of ``branch_mask``)."""
    return tuple((i, j) for i in range(nodes) for j in range(i + 1, nodes + 1))


def cell_sizes(config: DRNetConfig, image_size: int) -> tuple[int, ...]:
    """Map size each cell runs at on ``image_size`` px frames (8 and 4 px at 64)."""
    if image_size < 16:
        raise ConfigError(f"net.image_size = {image_size}: drnet needs at least 16 px (its stem divides it by 8)")
    size = pool(conv(image_size, 3, config.stem_width, 6, 2)[1], config.stem_width, STEM_POOL)[1]
    sizes = [size]
    for _ in config.cell_widths[1:]:
        sizes.append(max(1, sizes[-1] // 2))
    return tuple(sizes)


def unit_name(cell: int, part: str) -> str:
    """Name of a cell's unit in a trace (``cell`` 0-based): ``cell1.conv``, ``cell2.router``, ..."""
    return f"cell{cell + 1}.{part}"


def drnet_units(config: DRNetConfig, image_size: int, n_tasks: int, action_dim: int) -> UnitCatalog:
    """DRNet's units at ``image_size`` px (the module doc), each with its pixel twin's ops."""
    n = len(connections(config.nodes))
    stem, s = conv(image_size, 3, config.stem_width, 6, 2)
    stem_pool, s = pool(s, config.stem_width, STEM_POOL)
    units = [Unit("overhead", calls=1), Unit("stem", (stem, stem_pool))]
    c_in = config.stem_width
    for cell, width in enumerate(config.cell_widths):
        enter: list[Op] = []
        if cell > 0:
            op, s = pool(s, c_in, 2)
            enter.append(op)
        enter.append(conv(s, c_in, width, 1, 1)[0])
        elements = width * s * s
        nodes = [mix(j, elements) for j in range(1, config.nodes + 1)] + [mix(config.nodes, elements)]
        branch = (conv(s, width, width, 3, 1)[0], Op("mul", elements, f"gate x conv {elements}"))
        router = (
            conv(s, width, width, 3, 1)[0],
            pool(s, width, s)[0],  # average pool to 1 x 1
            linear(width + BUDGET_FEATURES + n_tasks, config.router_hidden),
            linear(config.router_hidden, n),
            linear(BUDGET_FEATURES, n),  # the budget's direct path to the gate logits
            Op("softmax", n, f"gates {n}"),
        )
        units += [
            Unit(unit_name(cell, "input"), tuple(enter)),
            Unit(unit_name(cell, "nodes"), tuple(nodes)),
            Unit(unit_name(cell, "conv"), branch),
            Unit(unit_name(cell, "router"), router, readbacks=1),  # the gates decide what is launched
        ]
        c_in = width
    head: list[Op] = []
    n_in = c_in * s * s + n_tasks
    for width in config.head_hidden:
        head.append(linear(n_in, width))
        n_in = width
    head.append(linear(n_in, 2 * action_dim))
    units.append(Unit("actor_head", tuple(head)))
    cells = len(config.cell_widths)
    units.append(Unit("latency_guard", (linear(cells + 1, 1),), engine="cpu"))
    return catalog(units)


def decision_units(config: DRNetConfig, conv_branches: list[int]) -> dict[str, dict[str, int]]:
    """Units one decision executes, per latency component, given each cell's conv branches run."""
    cells = len(config.cell_widths)
    base = {"overhead": 1, "stem": 1, "actor_head": 1}
    for cell in range(cells):
        base[unit_name(cell, "input")] = 1
        base[unit_name(cell, "nodes")] = 1
        base[unit_name(cell, "conv")] = int(conv_branches[cell])
    return {
        "selection": {unit_name(cell, "router"): 1 for cell in range(cells)},
        "adapter": {"latency_guard": cells},
        "base": base,
    }


__all__ = ["BUDGET_FEATURES", "cell_sizes", "connections", "decision_units", "drnet_units", "unit_name"]
