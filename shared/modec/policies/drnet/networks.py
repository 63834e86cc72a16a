"""DRNet's networks: the trunk (stem and cells), the RouterNets, the actor head, the shared-trunk critic.

Both realisations have the same topology and the same gates: on pixels the stem, input nodes,
branches and routers are the convolutions :mod:`modec.policies.drnet.twins` charges; on the state
each is a fc layer of the same width over the state + task one-hot (the routers' conv a fc C -> C,
no pooling). In a cell, connection e from node i to node j carries

    skip(x_i) + w_e * conv_e(x_i),   w_e = p_e if the conv branch is open, else 0 (skip only)

where p_e = sigmoid(router logit e) is the RouterNet's weight of the conv branch against the skip
(always available, weight 1), and node j averages its j connections. The cell's output is the mean
of its intermediate nodes. A conv branch that is not open is not computed: ``Cell.forward`` runs
only the connections in ``run``, one batched kernel per source node.

The critic shares the trunk (Table A.5: "actor and critic heads, sharing the DRNet trunk"): its twin
heads read the trunk with every conv branch open at weight 1 (the network the routers prune), and
only the critic's loss trains the trunk; the actor's loss trains the routers and the actor head,
through the gates, with the trunk's parameters held (as DrQ and SAC-AE share an encoder).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.policies.base import EnvSpec
from modec.policies.drnet.config import DRNetConfig
from modec.policies.drnet.latency import BranchLatency
from modec.policies.drnet.twins import BUDGET_FEATURES, STEM_POOL, cell_sizes, connections
from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN
from modec.policies.pixels import split
from modec.sac.learning import TwinCritic


def _held(tensor: Tensor, hold: bool) -> Tensor:
    return tensor.detach() if hold else tensor


def budget_features(remaining: Tensor, branch_ms: Tensor, cell: int, n: int) -> Tensor:
    """What router ``cell`` knows of the constraint (B, 2), from its device's latency table:

    * the share of this cell's n conv branches that fits the ms left if no later cell ran any;
    * the share of all conv work left (this cell's and later cells') that the ms left would pay for.

    Both are 1 without a deadline or before the device's table is fitted (``remaining`` inf)."""
    own = branch_ms[:, cell].clamp_min(1e-6)
    later = branch_ms[:, cell:].sum(1).clamp_min(1e-6) * n
    affordable = (remaining / own).floor().clamp(0, n) / n
    share = (remaining / later).clamp(0, 1)
    return torch.stack([affordable, share], 1)


def guard(p: Tensor, request: Tensor, remaining: Tensor, branch_ms: Tensor) -> Tensor:
    """The conv branches that run (B, n): the router's ``request``, less its least confident open
    branches (lowest ``p``) where the request would take more than the ``remaining`` ms at
    ``branch_ms`` (B,) each."""
    n = p.shape[1]
    allowed = (remaining / branch_ms.clamp_min(1e-6)).floor().clamp(0, n)
    order = torch.where(request, p, -1.0).argsort(dim=1, descending=True)
    rank = torch.empty_like(order).scatter_(1, order, torch.arange(n).expand_as(order))
    return request & (rank < allowed[:, None])


def _linear(n_in: int, n_out: int) -> tuple[Tensor, Tensor]:
    layer = nn.Linear(n_in, n_out)
    return layer.weight.detach().T.clone(), layer.bias.detach().clone()  # (in, out) for matmul


def _conv(c_in: int, c_out: int, kernel: int) -> tuple[Tensor, Tensor]:
    layer = nn.Conv2d(c_in, c_out, kernel)
    assert layer.bias is not None  # Conv2d has a bias unless bias=False
    return layer.weight.detach().clone(), layer.bias.detach().clone()


class Cell(nn.Module):
    """One cell: its input node and the conv branches of its connections, stacked per source node:
    ``branch_weight[i]`` holds the k = nodes - i branches leaving node i (towards nodes i + 1 ..
    nodes, in that order) as one layer of k x C outputs, so that all of them are one kernel."""

    def __init__(self, c_in: int, width: int, nodes: int, pixels: bool, downsample: bool) -> None:
        super().__init__()
        self.pixels, self.downsample, self.nodes, self.width = pixels, downsample, nodes, width
        links = connections(nodes)
        self.first = [links.index((i, i + 1)) for i in range(nodes)]  # each source's first connection
        make = (lambda: _conv(c_in, width, 1)) if pixels else (lambda: _linear(c_in, width))
        weight, bias = make()
        self.input_weight, self.input_bias = nn.Parameter(weight), nn.Parameter(bias)
        weights, biases = nn.ParameterList(), nn.ParameterList()
        for source in range(nodes):
            branches = [_conv(width, width, 3) if pixels else _linear(width, width) for _ in range(nodes - source)]
            # pixels: (k*C, C, 3, 3), the k convs' filters one after the other; state: (C, k*C)
            stacked = torch.cat([w for w, _ in branches], 0 if pixels else 1)
            weights.append(nn.Parameter(stacked))
            biases.append(nn.Parameter(torch.cat([b for _, b in branches])))  # (k*C,)
        self.branch_weight, self.branch_bias = weights, biases

    def _split(self, source: int, hold: bool = False) -> tuple[Tensor, Tensor]:
        """Node ``source``'s branches as (k, ...) views: weights (k, C, C[, 3, 3]) or (C, k, C), biases (k, C)."""
        weight, bias = _held(self.branch_weight[source], hold), _held(self.branch_bias[source], hold)
        k = self.nodes - source
        if self.pixels:
            return weight.unflatten(0, (k, self.width)), bias.view(k, self.width)
        return weight.unflatten(1, (k, self.width)), bias.view(k, self.width)

    def branch(self, connection: int) -> tuple[Tensor, Tensor]:
        """Connection ``connection``'s conv weight and bias (views into the stacked parameters)."""
        source = max(i for i, first in enumerate(self.first) if first <= connection)
        weight, bias = self._split(source)
        k = connection - self.first[source]
        return (weight[k] if self.pixels else weight[:, k]), bias[k]

    def enter(self, x: Tensor, hold: bool = False) -> Tensor:
        """The input node from the previous cell's output (or the stem's)."""
        weight, bias = _held(self.input_weight, hold), _held(self.input_bias, hold)
        if not self.pixels:
            return F.silu(x @ weight + bias)
        if self.downsample:
            x = F.max_pool2d(x, 2)
        return F.silu(F.conv2d(x, weight, bias))

    def _branches(self, x: Tensor, source: int, which: list[int] | None, hold: bool) -> Tensor:
        """Conv branches ``which`` (positions among ``source``'s; None: all) on node ``source``'s
        value ``x``, in one kernel: (B, k, C[, H, W])."""
        if which is None:
            weight, bias = _held(self.branch_weight[source], hold), _held(self.branch_bias[source], hold)
        else:  # only those: a smaller kernel (the acting path, batch 1)
            weight, bias = self._split(source, hold)
            weight = weight[which].flatten(0, 1) if self.pixels else weight[:, which].flatten(1)
            bias = bias[which].flatten()
        if self.pixels:
            return F.silu(F.conv2d(x, weight, bias, padding=1)).unflatten(1, (-1, self.width))
        return F.silu(torch.addmm(bias, x, weight)).unflatten(1, (-1, self.width))

    def forward(self, x0: Tensor, weight: Tensor | None, run: set[int] | None = None, hold: bool = False) -> Tensor:
        """The cell's output from its input node ``x0``. ``weight`` (B, n): each connection's conv
        weight (0: skip only; None: 1 everywhere); ``run``: the connections whose conv branch is
        computed (None: all). A connection outside ``run`` must have weight 0: only its skip counts."""
        extra: list[Tensor | None] = [None] * (self.nodes + 1)
        node, earlier, total = x0, x0, None
        for source in range(self.nodes):
            first, count = self.first[source], self.nodes - source
            which = None if run is None else [k for k in range(count) if first + k in run]
            if which is None or which:
                y = self._branches(node, source, which, hold)
                if weight is not None:
                    w = weight[:, first : first + count] if which is None else weight[:, [first + k for k in which]]
                    y = y * w.reshape(*w.shape, *([1] * (y.dim() - 2)))
                for position, k in enumerate(range(count) if which is None else which):
                    j = source + 1 + k  # the target node
                    so_far = extra[j]
                    extra[j] = y[:, position] if so_far is None else so_far + y[:, position]
            j = source + 1
            convs = extra[j]
            node = (earlier if convs is None else earlier + convs) / j  # the skips, then the convs
            earlier = earlier + node
            total = node if total is None else total + node
        assert total is not None  # nodes >= 1 (DRNetConfig.nodes)
        return total / self.nodes


class Trunk(nn.Module):
    """Stem and cells: everything the actor and the critic share (the routers are not part of it)."""

    def __init__(self, env: EnvSpec, config: DRNetConfig, image_size: int) -> None:
        super().__init__()
        self.pixels, self.image_size = env.pixels, image_size
        weight, bias = _conv(3, config.stem_width, 6) if env.pixels else _linear(env.obs_dim, config.stem_width)
        self.stem_weight, self.stem_bias = nn.Parameter(weight), nn.Parameter(bias)
        widths = config.widths(env.pixels)
        inputs = (config.stem_width, *widths[:-1])
        self.cells = nn.ModuleList(
            Cell(c_in, width, config.nodes, env.pixels, downsample=cell > 0)
            for cell, (c_in, width) in enumerate(zip(inputs, widths, strict=True))
        )
        if env.pixels:
            self.feature_dim = widths[-1] * cell_sizes(config, image_size)[-1] ** 2 + env.n_tasks
        else:
            self.feature_dim = widths[-1]

    def stem(self, obs: Tensor, hold: bool = False) -> tuple[Tensor, Tensor | None]:
        """The stem's map (or vector) and, on pixels, the task one-hot (on the state it is in the input)."""
        weight, bias = _held(self.stem_weight, hold), _held(self.stem_bias, hold)
        if not self.pixels:
            return F.silu(obs @ weight + bias), None
        image, onehot = split(obs, self.image_size)
        x = F.silu(F.conv2d(image, weight, bias, stride=2, padding=2))
        return F.max_pool2d(x, STEM_POOL), onehot

    def features(self, x: Tensor, onehot: Tensor | None) -> Tensor:
        """What the heads read: the last cell's output flattened (with the task one-hot on pixels)."""
        flat = x.flatten(1)
        return flat if onehot is None else torch.cat([flat, onehot], 1)

    def each_cell(self) -> Iterator[Cell]:
        """The cells, in order (typed: iterating an nn.ModuleList yields Modules)."""
        return cast(Iterator[Cell], iter(self.cells))

    def full(self, obs: Tensor) -> Tensor:
        """The heads' input with every conv branch open at weight 1 (the critic's view)."""
        x, onehot = self.stem(obs)
        for cell in self.each_cell():
            x = cell(cell.enter(x), None)
        return self.features(x, onehot)


class Router(nn.Module):
    """A cell's RouterNet: [3x3, 1, C] (a fc on the state), average pool, the 16-d fc over those
    features, the budget features and (pixels) the task one-hot, then one gate logit per connection;
    beside it a direct linear path from the budget features to the logits. That path starts so that
    gate e (connection order) opens when the cell's affordable share exceeds (e + 1/2) / n: a fresh
    router asks for the conv branches that fit, and learning decides which ones and how many."""

    def __init__(self, width: int, n: int, config: DRNetConfig, pixels: bool, n_tasks: int) -> None:
        super().__init__()
        if pixels:
            self.features = nn.Sequential(
                nn.Conv2d(width, width, 3, padding=1), nn.SiLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten()
            )
        else:
            self.features = nn.Sequential(nn.Linear(width, width), nn.SiLU())
        extra = BUDGET_FEATURES + (n_tasks if pixels else 0)
        hidden, out = nn.Linear(width + extra, config.router_hidden), nn.Linear(config.router_hidden, n)
        self.gate = nn.Sequential(hidden, nn.SiLU(), out)
        self.budget = nn.Linear(BUDGET_FEATURES, n)
        with torch.no_grad():
            out.weight.mul_(0.1)  # the learned part starts small beside the budget's
            out.bias.zero_()
            self.budget.weight.zero_()
            self.budget.weight[:, 0] = config.budget_gain
            self.budget.bias.copy_(-config.budget_gain * (torch.arange(n) + 0.5) / n)

    def forward(self, x0: Tensor, budget: Tensor, onehot: Tensor | None = None) -> Tensor:
        parts = [self.features(x0), budget] if onehot is None else [self.features(x0), budget, onehot]
        return self.gate(torch.cat(parts, 1)) + self.budget(budget)


@dataclass(frozen=True)
class Decision:
    """One decision (or a batch's, :meth:`DRNetNetwork.decide_rows`): the action's distribution,
    what ran, what the routers asked for."""

    mean: Tensor
    log_std: Tensor
    gates: Tensor  # (cells, n) bool: conv branches that ran ((B, cells, n) for a batch)
    request: Tensor  # (cells, n) bool: conv branches the routers asked for ((B, cells, n) for a batch)
    wall_ms: dict[str, float]  # host time per latency component


@dataclass(frozen=True)
class Routes:
    """The learner's per-row view of the routers' decisions."""

    remaining_ms: Tensor  # (B,) ms the conv branches may take (inf: no table or no deadline)
    request_ms: Tensor  # (B,) ms the routers' requests would take; straight-through in the gates
    usage: Tensor  # (B,) share of conv branches that ran


class DRNetNetwork(nn.Module):
    """What the learner publishes and an actor runs: trunk, routers, actor head, latency table."""

    def __init__(self, env: EnvSpec, config: DRNetConfig, image_size: int) -> None:
        super().__init__()
        self.config = config
        self.n = len(connections(config.nodes))
        self.trunk = Trunk(env, config, image_size)
        self.routers = nn.ModuleList(
            Router(width, self.n, config, env.pixels, env.n_tasks) for width in config.widths(env.pixels)
        )
        head: list[nn.Module] = []
        width = self.trunk.feature_dim
        for out in config.head_hidden:
            head += [nn.Linear(width, out), nn.SiLU()]
            width = out
        self.head = nn.Sequential(*head, nn.Linear(width, 2 * env.action_dim))
        self.latency = BranchLatency(len(config.cell_widths))

    def _out(self, x: Tensor, onehot: Tensor | None) -> tuple[Tensor, Tensor]:
        mean, log_std = self.head(self.trunk.features(x, onehot)).chunk(2, dim=-1)
        return mean, LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(log_std) + 1)

    def forward(self, obs: Tensor, gates: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The actor with fixed gates, (cells, n) bool shared by the batch (None: every conv branch),
        weighted by the routers as on the device (no deadline in their budget features); conv
        branches outside ``gates`` are not computed."""
        x, onehot = self.trunk.stem(obs)
        budget = torch.ones(obs.shape[0], BUDGET_FEATURES)
        for c, (cell, router) in enumerate(zip(self.trunk.each_cell(), self.routers, strict=True)):
            x0 = cell.enter(x)
            p = torch.sigmoid(router(x0, budget, onehot))
            open_ = torch.ones(self.n, dtype=torch.bool) if gates is None else gates[c]
            x = cell(x0, torch.where(open_, p, 0.0), set(open_.nonzero().flatten().tolist()))
        return self._out(x, onehot)

    def decide(
        self, obs: Tensor, constraint_ms: float, device: int, draw: Callable[[int], Tensor] | None = None
    ) -> Decision:
        """One decision for ``obs`` (1, obs_dim) under ``constraint_ms`` on device index ``device``:
        each router asks for the conv branches whose weight beats the skip's (p > 0.5), the device's
        latency table closes the least confident of them that do not fit, then the cell runs only
        those. ``draw(cell) -> (1, n) bool`` replaces the request (a device's sampling phase);
        without a deadline every conv branch runs."""
        one = None if draw is None else lambda cell, _rows: draw(cell)
        rows = self.decide_rows(obs, torch.tensor([constraint_ms]), device, one)
        return Decision(rows.mean, rows.log_std, rows.gates[0], rows.request[0], rows.wall_ms)

    def decide_rows(
        self, obs: Tensor, constraint_ms: Tensor, device: int, draw: Callable[[int, int], Tensor] | None = None
    ) -> Decision:
        """:meth:`decide` for every row of ``obs`` (B, obs_dim) under its own constraint (B,): the
        same decision each row gets alone (a cell computes the conv branches any row opened, at
        weight 0 in the rows that closed them, which adds nothing to those rows). ``draw(cell, B)
        -> (B, n) bool`` replaces the requests; the gates and requests are (B, cells, n), the wall
        times the batch's per row."""
        clock = time.perf_counter
        wall = dict.fromkeys(("selection", "adapter", "base"), 0.0)
        start = clock()
        batch = obs.shape[0]
        unlimited = torch.isinf(constraint_ms)[:, None]
        remaining, branch_ms = self.latency.remaining(constraint_ms, torch.full((batch,), device))
        x, onehot = self.trunk.stem(obs)
        gates, requests = [], []
        for c, (cell, router) in enumerate(zip(self.trunk.each_cell(), self.routers, strict=True)):
            x0 = cell.enter(x)
            routed = clock()
            wall["base"] += routed - start
            p = torch.sigmoid(router(x0, budget_features(remaining, branch_ms, c, self.n), onehot))
            guarded = clock()
            wall["selection"] += guarded - routed
            request = p > 0.5
            if bool(unlimited.all()):  # no deadline: every conv branch (and nothing drawn)
                chosen = torch.ones_like(request)
            else:
                chosen = draw(c, batch) if draw is not None else guard(p, request, remaining, branch_ms[:, c])
                chosen = chosen | unlimited
            remaining = remaining - branch_ms[:, c] * chosen.sum(1)
            start = clock()
            wall["adapter"] += start - guarded
            x = cell(x0, torch.where(chosen, p, 0.0), set(chosen.any(0).nonzero().flatten().tolist()))
            gates.append(chosen)
            requests.append(request)
        mean, log_std = self._out(x, onehot)
        wall["base"] += clock() - start
        per_row = {k: v * 1e3 / batch for k, v in wall.items()}
        return Decision(mean, log_std, torch.stack(gates, 1), torch.stack(requests, 1), per_row)

    def route_rows(
        self,
        obs: Tensor,
        constraint_ms: Tensor,
        device: Tensor,
        override: Tensor | None = None,
        use_override: Tensor | None = None,
        hold_trunk: bool = False,
    ) -> tuple[Tensor, Tensor, Routes]:
        """Every row's own decision (the learner's path: every conv branch computed, unopened ones
        at weight 0). Gates are hard in the forward pass and straight-through in the backward one
        (d w / d p = 1 whether open or not). Rows where ``use_override`` (B,) is set run the gates
        ``override`` (B, cells, n) instead of the routers' (random or executed gates); the routers
        still weight them. ``hold_trunk``: the trunk's parameters get no gradient."""
        remaining, branch_ms = self.latency.remaining(constraint_ms, device)
        start = remaining
        request_ms = torch.zeros(obs.shape[0])
        ran = torch.zeros(obs.shape[0])
        x, onehot = self.trunk.stem(obs, hold_trunk)
        for c, (cell, router) in enumerate(zip(self.trunk.each_cell(), self.routers, strict=True)):
            x0 = cell.enter(x, hold_trunk)
            p = torch.sigmoid(router(x0, budget_features(remaining, branch_ms, c, self.n), onehot))
            request = p > 0.5
            chosen = guard(p, request, remaining, branch_ms[:, c])
            if override is not None and use_override is not None:
                chosen = torch.where(use_override[:, None], override[:, c], chosen)
            request_ms = request_ms + branch_ms[:, c] * (request.float() + p - p.detach()).sum(1)
            remaining = remaining - branch_ms[:, c] * chosen.sum(1)
            ran = ran + chosen.sum(1)
            x = cell(x0, torch.where(chosen, p, p - p.detach()), None, hold_trunk)
        mean, log_std = self._out(x, onehot)
        return mean, log_std, Routes(start, request_ms, ran / (self.n * len(self.routers)))


class DRNetCritic(nn.Module):
    """Twin Q heads on the actor's trunk (shared, every conv branch open): Q(obs, action) -> (2, B)."""

    def __init__(
        self,
        trunk: Trunk,
        action_dim: int,
        hidden: tuple[int, ...],
        generator: torch.Generator,
        layernorm: bool = False,
    ) -> None:
        super().__init__()
        self.trunk = trunk
        self.q = TwinCritic(trunk.feature_dim, action_dim, hidden, generator, layernorm)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        return self.q(self.trunk.full(obs), action)


__all__ = ["Cell", "DRNetCritic", "DRNetNetwork", "Decision", "Router", "Routes", "Trunk", "budget_features", "guard"]
