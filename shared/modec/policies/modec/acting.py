"""MoDeC on the device: adapter, then module selection, then the base network with that mask.

Per step: pi_ms gives the mask for every module budget k in one forward; this device's adapter
bounds each mask's decision latency from its modules per layer; the largest k whose bound fits
the step's constraint runs (the smallest, k = L, if none does). Until the device's adapter is
fitted (its first ``adapter_samples`` steps: the adapter-sampling phase) k is drawn uniformly, so
the samples cover every utilisation. The policy never reads the device profile.
"""

from __future__ import annotations

import math
import time
from types import MappingProxyType

import numpy as np
import torch

from modec.emulation.costs import Unit, UnitCatalog, catalog, linear
from modec.emulation.devices import ExecutionTrace
from modec.emulation.twins import adapter_unit, modular_base_units, module_unit, selector_unit
from modec.policies.base import EnvSpec, ExecutedColumns, PolicyOutput
from modec.policies.inference import SoftModularForward, draw_action, draw_actions
from modec.policies.modec.config import ModecConfig
from modec.policies.modec.networks import DeviceAdapter, ModecNetwork, layer_counts
from modec.policies.networks import SoftModularActor
from modec.topology import ModularNetConfig


def cpu_selector_unit(obs_dim: int, config: ModularNetConfig, hidden: int) -> Unit:
    """pi_ms as it runs in the ``cpu`` variant: its own fc layers, on the device's CPU."""
    n, k = config.layers * config.modules, config.layers * config.modules - config.layers + 1
    ops = (linear(obs_dim, 64), linear(64, 128), linear(128, hidden), linear(hidden, hidden), linear(hidden, k * n))
    return Unit("selection_network", ops, calls=1, engine="cpu")


def modec_units(env: EnvSpec, net: ModularNetConfig, modec: ModecConfig) -> UnitCatalog:
    """Base network, selector (its variant's twin) and adapter: what a MoDeC trace counts."""
    cpu = modec.selector == "cpu" and not env.pixels  # on pixels the selector needs the frame: A.3's convs
    selector = cpu_selector_unit(env.obs_dim, net, modec.selector_hidden) if cpu else selector_unit(net)
    # the cpu selector and the adapter are two small MLPs run one after the other in one CPU call
    adapter = adapter_unit(modec.adapter_hidden, own_call=not cpu)
    return catalog([*modular_base_units(net, env.n_tasks, env.action_dim).values(), selector, adapter])


class ModecPolicy:
    """The acting side of ``modec`` on one device (``device`` names its adapter, nothing else)."""

    name = "modec"

    def __init__(self, env: EnvSpec, net: ModularNetConfig, modec: ModecConfig, device: str, seed: int = 0) -> None:
        self.network = ModecNetwork(env, net, modec.selector_hidden, modec.adapter_hidden)
        self.config, self.device = net, device
        self.units = modec_units(env, net, modec)
        self.rng = np.random.default_rng([seed, 0xADA])  # budgets drawn while the adapter samples
        self.noise = np.random.default_rng([seed, 0x57A])  # exploration noise
        base = self.network.base  # on the state, its batch-1 forward runs in numpy on the same weights
        self.forward = SoftModularForward(base) if isinstance(base, SoftModularActor) else None
        self._fixed = {"overhead": 1, "state_encoder": 1, "task_encoder": 1, "routing": 1, "actor_head": 1}
        self._selection = MappingProxyType({"selection_network": 1})
        self._adapter = MappingProxyType({"device_adapter": 1})

    @property
    def adapter(self) -> DeviceAdapter:
        return self.network.adapter(self.device)

    def smallest_units(self) -> dict[str, dict[str, int]]:
        """Selection, adapter and one module per layer (every layer's modules cost the same)."""
        base = {**self._fixed, **{module_unit(layer): 1 for layer in range(self.config.layers)}}
        return {"selection": dict(self._selection), "adapter": dict(self._adapter), "base": base}

    @torch.inference_mode()
    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput:
        cfg = self.config
        x = torch.from_numpy(obs).unsqueeze(0)
        t0 = time.perf_counter()
        masks = self.network.selector.masks(x)[0]  # (K, L*M)
        t1 = time.perf_counter()
        ks = self.network.selector.k
        if math.isinf(constraint_ms):  # no deadline: the full network
            choice = len(ks) - 1
        elif bool(self.adapter.fitted):
            bound = self.adapter.bound_ms(layer_counts(masks, cfg.layers, cfg.modules))
            fits = (bound <= constraint_ms).nonzero()
            choice = int(fits.max()) if len(fits) else 0
        else:  # adapter sampling: every utilisation, so the adapter can learn them all
            choice = int(self.rng.integers(0, len(ks)))
        t2 = time.perf_counter()
        mask = masks[choice].reshape(cfg.layers, cfg.modules)
        action = draw_action(self.network.base, self.forward, obs, self.noise, deterministic or mean_action, mask)
        t3 = time.perf_counter()
        counts = mask.sum(1).tolist()
        base = {**self._fixed, **{module_unit(layer): int(n) for layer, n in enumerate(counts)}}
        trace = ExecutionTrace(
            units={"selection": self._selection, "adapter": self._adapter, "base": base},
            wall_ms={"selection": (t1 - t0) * 1e3, "adapter": (t2 - t1) * 1e3, "base": (t3 - t2) * 1e3},
            catalog=self.units,
            executed_fraction=float(mask.sum()) / mask.numel(),
        )
        executed: ExecutedColumns = {"module_mask": mask.numpy().copy(), "module_budget": np.int16(ks[choice])}
        return PolicyOutput(action=action, trace=trace, executed=executed)

    @torch.inference_mode()
    def act_batch(
        self, obs: np.ndarray, constraints_ms: np.ndarray, deterministic: bool = False, mean_action: bool = False
    ) -> list[PolicyOutput]:
        """:meth:`act` for every row of ``obs`` under its own constraint, each stage one forward
        for all rows (see :func:`modec.policies.base.act_batch`)."""
        cfg, n = self.config, len(obs)
        x = torch.from_numpy(np.ascontiguousarray(obs))
        t0 = time.perf_counter()
        masks = self.network.selector.masks(x)  # (B, K, L*M)
        t1 = time.perf_counter()
        ks = self.network.selector.k
        constraints = torch.as_tensor(np.asarray(constraints_ms, dtype=np.float32))
        if bool(self.adapter.fitted):  # the largest budget whose bound fits, else the smallest
            fits = self.adapter.bound_ms(layer_counts(masks, cfg.layers, cfg.modules)) <= constraints[:, None]
            choice = torch.where(fits, torch.arange(len(ks)), 0).max(1).values
        else:  # adapter sampling: every utilisation
            choice = torch.from_numpy(self.rng.integers(0, len(ks), size=n))
        choice = torch.where(torch.isinf(constraints), len(ks) - 1, choice)  # no deadline: the full network
        t2 = time.perf_counter()
        mask = masks[torch.arange(n), choice].reshape(n, cfg.layers, cfg.modules)
        actions = draw_actions(self.network.base, obs, self.noise, deterministic or mean_action, mask)
        t3 = time.perf_counter()
        wall = {"selection": (t1 - t0) * 1e3 / n, "adapter": (t2 - t1) * 1e3 / n, "base": (t3 - t2) * 1e3 / n}
        counts, budgets = mask.sum(2).tolist(), ks[choice].tolist()
        masks_np = mask.numpy()
        out = []
        for row in range(n):
            base = {**self._fixed, **{module_unit(layer): int(c) for layer, c in enumerate(counts[row])}}
            trace = ExecutionTrace(
                units={"selection": self._selection, "adapter": self._adapter, "base": base},
                wall_ms=wall,
                catalog=self.units,
                executed_fraction=sum(counts[row]) / masks_np[row].size,
            )
            columns: ExecutedColumns = {"module_mask": masks_np[row].copy(), "module_budget": np.int16(budgets[row])}
            out.append(PolicyOutput(action=actions[row], trace=trace, executed=columns))
        return out
