"""D2NN on the device: the control nodes pick each layer's modules, the regular nodes run only those.

Per step the control nodes run in order, layer 1 first. Node l is allowed the subsets of its
layer no larger than what fits the step's constraint on this device, by the device's latency
table (:mod:`modec.policies.d2nn.latency`), given the modules the nodes before it chose and one
module in every later layer; among those it takes the best by its Q-values (deterministic) or
draws one by soft Q-learning's policy (training: the reference policy of
:mod:`~modec.policies.d2nn.networks` reweighted by exp(Q / control_alpha)). When
not even one module per layer fits, every node is held to one module (the cheapest decision).
Without a deadline (an infinite constraint) every module runs. While the device's table is not
fitted (its first ``latency_samples`` steps: the sampling phase) each node draws a module count
uniformly from 1..M and a subset of that size uniformly, so the samples cover every utilisation;
the control nodes still run, so their cost is in every sample.

Charges: the control nodes as one invocation of Table A.3's network (its convs once, then each
node's fc layers and a latency-bound op) with one readback, in the "selection" component; the
base network's fixed units and the modules that ran in "base". ``executed_fraction`` = the share
of the L x M modules that ran.
"""

from __future__ import annotations

import math
import time
from types import MappingProxyType

import numpy as np
import torch

from modec.emulation.costs import Op, Unit, UnitCatalog, catalog, linear
from modec.emulation.devices import ExecutionTrace
from modec.emulation.twins import modular_base_units, module_unit, selector_unit
from modec.policies.base import EnvSpec, ExecutedColumns, PolicyOutput
from modec.policies.d2nn.config import D2NNConfig
from modec.policies.d2nn.latency import SLACK_RANGE
from modec.policies.d2nn.networks import FEATURES, D2NNNetwork, check_net
from modec.sac.learning import sample_action
from modec.topology import ModularNetConfig

CONTROL_UNIT = "control_nodes"
FIXED_UNITS = ("overhead", "state_encoder", "task_encoder", "routing", "actor_head")


def control_unit(net: ModularNetConfig, hidden: int) -> Unit:
    """The L control nodes as one invocation of Table A.3's network, with their mask read back."""
    n_in = FEATURES + net.layers * net.modules + 2
    extractor = [op for op in selector_unit(net).ops if op.kind != "linear"]  # its pools and convs
    node = [
        linear(n_in, hidden),
        linear(hidden, hidden),
        linear(hidden, 2**net.modules - 1),
        Op("linear", net.layers + 1, f"latency bound {net.layers + 1}"),
    ]
    return Unit(CONTROL_UNIT, (*extractor, *node * net.layers), calls=1, readbacks=1)


def d2nn_units(env: EnvSpec, net: ModularNetConfig, hidden: int) -> UnitCatalog:
    """Regular nodes and control nodes: what a D2NN trace counts."""
    return catalog([*modular_base_units(net, env.n_tasks, env.action_dim).values(), control_unit(net, hidden)])


class D2NNPolicy:
    """The acting side of ``d2nn`` on one device (``device`` names its row of the latency table)."""

    name = "d2nn"

    def __init__(self, env: EnvSpec, net: ModularNetConfig, d2nn: D2NNConfig, device: str, seed: int = 0) -> None:
        check_net(net)
        self.network = D2NNNetwork(env, net, d2nn.control_hidden)
        self.network.latency.is_fitted(device)  # an unknown device fails here, not at the first step
        self.config, self.d2nn, self.device = net, d2nn, device
        self.units = d2nn_units(env, net, d2nn.control_hidden)
        self.rng = np.random.default_rng([seed, 0xD2])  # sampling-phase masks and Boltzmann draws
        sizes = self.network.control.sizes.numpy()
        self._sizes = sizes.tolist()
        self._by_size = {n: np.flatnonzero(sizes == n) for n in range(1, net.modules + 1)}
        self._selection = MappingProxyType({CONTROL_UNIT: 1})

    def smallest_units(self) -> dict[str, dict[str, int]]:
        """The control nodes and one module per layer."""
        base = {**dict.fromkeys(FIXED_UNITS, 1), **{module_unit(layer): 1 for layer in range(self.config.layers)}}
        return {"selection": dict(self._selection), "base": base}

    def _choose(self, q: torch.Tensor, fit: int, deterministic: bool) -> int:
        control = self.network.control
        allowed = control.sizes <= fit
        if deterministic:  # the greedy subset
            return int(q.masked_fill(~allowed, -torch.inf).argmax())
        p = control.log_policy(q, allowed, self.d2nn.control_alpha).exp().double().numpy()
        return int(self.rng.choice(len(p), p=p / p.sum()))

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        return self.act_batch(obs[None], np.array([constraint_ms]), deterministic, mean_action)[0]

    @torch.inference_mode()
    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """Each control node decides every row in one forward, then the base runs every row's mask
        in one (see :func:`modec.policies.base.act_batch`; while the device samples, the random
        masks are drawn node by node across the rows, not row by row)."""
        cfg, control = self.config, self.network.control
        m, n = cfg.modules, len(obs)
        x = torch.from_numpy(np.ascontiguousarray(obs))
        t0 = time.perf_counter()
        budget = self.network.latency.budget(self.device)
        constraints = [float(c) for c in constraints_ms]
        unlimited = [math.isinf(c) for c in constraints]
        known = torch.full((n,), float(budget is not None))
        features = control.features(x)
        before = torch.zeros(n, cfg.layers * m)
        slack, fit = np.zeros((n, cfg.layers), np.float32), np.full((n, cfg.layers), m, np.int8)
        counts: list[list[int]] = [[] for _ in range(n)]
        for layer in range(cfg.layers):
            for row in range(n):
                if budget is not None and not unlimited[row]:
                    slack[row, layer], fit[row, layer] = budget.node(constraints[row], layer, counts[row])
                elif budget is not None:
                    slack[row, layer] = SLACK_RANGE[1]
            node_slack = torch.from_numpy(np.ascontiguousarray(slack[:, layer]))
            q = control.q(layer, control.inputs(features, before, node_slack, known))
            for row in range(n):
                if unlimited[row]:
                    choice = len(control.sizes) - 1
                elif budget is None:
                    choice = int(self.rng.choice(self._by_size[int(self.rng.integers(1, m + 1))]))
                else:
                    choice = self._choose(q[row], int(fit[row, layer]), deterministic)
                before[row, layer * m : (layer + 1) * m] = control.subsets[choice]
                counts[row].append(self._sizes[choice])
        t1 = time.perf_counter()
        mask = before.reshape(n, cfg.layers, m).bool()
        mean, log_std = self.network.base(x, mask)
        actions = torch.tanh(mean) if deterministic or mean_action else sample_action(mean, log_std)[0]
        t2 = time.perf_counter()
        wall = {"selection": (t1 - t0) * 1e3 / n, "base": (t2 - t1) * 1e3 / n}
        masks, actions_np = mask.numpy(), actions.numpy()
        out = []
        for row in range(n):
            base = {**dict.fromkeys(FIXED_UNITS, 1), **{module_unit(layer): c for layer, c in enumerate(counts[row])}}
            trace = ExecutionTrace(
                units={"selection": self._selection, "base": base},
                wall_ms=wall,
                catalog=self.units,
                executed_fraction=sum(counts[row]) / masks[row].size,
            )
            executed: ExecutedColumns = {
                "module_mask": masks[row].copy(),
                "control_slack": slack[row].copy(),
                "control_fit": fit[row].copy(),
                "control_sampled": np.bool_(budget is None),
            }
            out.append(PolicyOutput(action=actions_np[row].copy(), trace=trace, executed=executed))
        return out


__all__ = ["CONTROL_UNIT", "D2NNPolicy", "control_unit", "d2nn_units"]
