"""MoDeC's learner: the base network by SAC under each row's mask, pi_ims by discrete soft
actor-critic, pi_ms by distillation, and one device adapter per device from its latency samples.

Schedules (rates per env step received, Table A.4's alternation):

* ``base``: SAC (or DAgger's regression) on each row under its executed module mask (the actor
  is trained as the device ran it), and a share ``base_mask_mix`` of the rows under the mask of
  another budget, for budgets the devices rarely run at: by ``base_mask_rule`` sandwich (the
  default) DS-Net's sandwich rule over budgets, the largest, the smallest or a uniform one, under
  pi_ms's mask for the row's observation at that budget (the mask the device would run), or a
  random feasible mask of a uniform budget. The share is 0.5 under DAgger by default (the tightest
  budgets learned no longer only from the few rows that ran there) and 0 under SAC, where 0.5 of
  random masks learned far worse (1.7% success over the seed10 tasks against 20 to 40% without,
  one training run each). Rate and minibatch: ``--sac.*`` or ``--imitation.*``.
* ``selector``: pi_ims, an iterative choice of modules, one per step of a decision that ends
  when k modules are picked. The executed mask of a transition is replayed as one such episode
  (its modules in a random order; every order of a feasible mask obeys the picking rule). The
  reward, paid when the k-th module is picked:

      R_ims = r - miss_penalty * deadline_miss

  where r is the task reward the environment paid for the step the mask decided and
  deadline_miss whether that decision missed its deadline (the seed names R_ims without a
  formula). Within a decision there is no discount. Table A.4's "temperature 1.0" for pi_ims is
  read as the target-network update rate (``selector_tau``: a hard copy each update, as 0.005
  is the base's soft-update rate); the entropy temperature is fixed (``selector_alpha``).
* ``distill``: pi_ms learns to emit pi_ims's greedy masks for every budget k at once:
  per-module binary cross-entropy between pi_ms's logits for k and pi_ims's final mask for k.

Device adapters are fitted outside the schedules (:meth:`ModecLearner.maintain`): as soon as a
device has ``adapter_samples`` rows in the replay (the adapter-sampling phase before that), and
again after every ``adapter_refit_every`` new rows, on its latest samples: an MLP from modules
per layer to decision latency, Adam, minibatch 16, 100 epochs, lr 1e-3 (Table A.4); its bound is
the prediction times (1 + the ``adapter_quantile`` of the samples' relative residuals).
"""

from __future__ import annotations

import copy
from collections.abc import Generator, Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modec.emulation.devices import PROFILES, device_index
from modec.imitation.config import LearningPlan
from modec.learning.replay import ReplayBuffer, device_rows
from modec.learning.schedule import Schedule, after_sac
from modec.learning.scheduled import ScheduledLearner, UpdateFn
from modec.policies.base import EnvSpec
from modec.policies.choices import DeviceFitter, FitSteps
from modec.policies.modec.config import ModecConfig
from modec.policies.modec.networks import DeviceAdapter, IterativeSelector, ModecNetwork, layer_counts, project
from modec.policies.sac import SAC_FIGURES, ActingUpdate, acting_schedule, describe_learning, make_critic
from modec.sac.config import SACConfig
from modec.sac.learning import SAC
from modec.topology import ModularNetConfig

SELECTOR_FIGURES: dict[str, tuple[str, str]] = {
    "critic_loss": ("selector critic loss", "R_ims^2"),
    "actor_loss": ("selector actor loss", "alpha*log pi - Q"),
    "entropy": ("selector entropy", "nats"),
    "r_ims": ("selector reward", "R_ims"),
}
DISTILL_FIGURES: dict[str, tuple[str, str]] = {
    "bce_loss": ("distillation loss", "BCE"),
    "agreement": ("distillation agreement", "fraction of modules"),
}
ADAPTER_FIGURES: dict[str, tuple[str, str]] = {
    **{f"{device}_abs_error_ms": ("adapter error, predicted vs charged", "ms") for device in PROFILES},
    **{f"{device}_margin": ("adapter safety margin", "fraction of prediction") for device in PROFILES},
}


def mask_mix(modec: ModecConfig, learning: LearningPlan) -> float:
    """The share of base rows trained under another budget's mask: ``base_mask_mix``, or by
    default 0.5 under DAgger's regression and none under SAC (see :class:`ModecConfig`)."""
    if modec.base_mask_mix is not None:
        return modec.base_mask_mix
    return 0.5 if learning.dagger else 0.0


class AdapterFitter(DeviceFitter):
    """When each device's adapter is (re)fitted, and the log of its fits (:class:`DeviceFitter`).
    A fit trains a copy of the device's adapter (100 epochs by default: tens of seconds on a slow
    machine), so the learner runs it beside its loop."""

    def __init__(self, learner: ModecLearner, modec: ModecConfig) -> None:
        super().__init__(modec.adapter_samples, modec.adapter_quantile, modec.adapter_refit_every)
        self.learner, self.min_samples = learner, modec.adapter_batch

    def target(self, device: str) -> nn.Module:
        return self.learner.network.adapter(device)

    def rows_of(self, replay: ReplayBuffer, device: str) -> tuple[Tensor, Tensor] | None:
        counts, latency = self.learner.latest_samples(replay, device)
        return (counts, latency) if len(latency) >= self.min_samples else None

    def fit(self, device: str, samples: Any, model: nn.Module) -> FitSteps:
        counts, latency = samples
        assert isinstance(model, DeviceAdapter)
        fits = self.log.get(device, {}).get("fits", 0)
        entropy = np.random.SeedSequence([self.learner.seed, device_index(device), int(fits)]).generate_state(1)[0]
        generator = torch.Generator().manual_seed(int(entropy))  # its own: the learner's draws are its updates'
        figures = yield from self.learner.adapter_fit_steps(device, counts, latency, model, generator)
        return len(latency), figures

    def applied(self, device: str, samples: Any) -> None:
        counts, latency = samples
        self.learner.adapter_samples[device] = {"counts": counts.clone(), "latency_ms": latency.clone()}


class ModecLearner(ScheduledLearner[ModecNetwork]):
    """All of MoDeC's training, behind the PolicyLearner interface."""

    sampling_label = "adapter sampling"

    def __init__(
        self,
        env: EnvSpec,
        net: ModularNetConfig,
        sac: SACConfig,
        modec: ModecConfig,
        seed: int,
        learning: LearningPlan | None = None,
    ) -> None:
        self.env, self.net, self.modec, self.learning = env, net, modec, learning or LearningPlan()
        self.mask_mix = mask_mix(modec, self.learning)
        network = ModecNetwork(env, net, modec.selector_hidden, modec.adapter_hidden)
        self.sac = SAC(
            network.base,
            env.obs_dim,
            env.action_dim,
            sac,
            seed=seed,
            condition="module_mask",
            critic=make_critic(env, sac),
            n_tasks=env.n_tasks,
        )
        self.ims = IterativeSelector(env, net, modec.selector_hidden)
        self.ims_target = copy.deepcopy(self.ims).requires_grad_(False)
        self.ims_critic_opt = torch.optim.Adam(
            [*self.ims.extractor.parameters(), *self.ims.q1.parameters(), *self.ims.q2.parameters()],
            lr=modec.selector_lr,
            fused=True,
        )
        self.ims_actor_opt = torch.optim.Adam(self.ims.actor.parameters(), lr=modec.selector_lr, fused=True)
        self.distill_opt = torch.optim.Adam(network.selector.parameters(), lr=modec.distill_lr, fused=True)
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.rng = np.random.default_rng([seed, 0x1E5])
        self.adapter_samples: dict[str, dict[str, Tensor]] = {}  # device -> the samples it was fitted on
        self.fitter = AdapterFitter(self, modec)
        self.acting: ActingUpdate | None = None  # the base network's update (when it is trained)
        super().__init__(network, self._schedules(sac, modec))

    def _schedules(self, sac: SACConfig, modec: ModecConfig) -> list[tuple[Schedule, UpdateFn]]:
        schedules: list[tuple[Schedule, UpdateFn]] = []
        if "base" in modec.train:
            base = acting_schedule("base", sac, self.learning, ("module_mask",), ("base actor", "critic", "log_alpha"))
            self.acting = ActingUpdate(self.sac, self.learning, base, lambda: self.done("base"), self._mix_masks)
            schedules.append((base, self.acting))
        if "selector" in modec.train:
            selector = Schedule(
                "selector",
                modec.selector_ratio,
                modec.selector_batch,
                after_sac(sac, modec.selector_batch),
                ("obs", "module_mask", "reward", "deadline_miss"),
                ("pi_ims actor", "pi_ims critics"),
                stop_step=modec.selector_steps,
            )
            schedules.append((selector, self._selector_update))
        if "distill" in modec.train:
            stop = None if modec.distill_steps is None else modec.distill_start + modec.distill_steps
            distill = Schedule(
                "distill",
                modec.distill_ratio,
                modec.distill_batch,
                after_sac(sac, modec.distill_batch),
                ("obs",),
                ("pi_ms",),
                start_step=modec.distill_start,
                stop_step=stop,
            )
            schedules.append((distill, lambda minibatch: self._distill_update(minibatch["obs"])))
        return schedules  # none (adapters only): the skeleton's idle schedule keeps flow control sane

    def _mix_masks(self, minibatch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Replace a share of the rows' masks by masks of other budgets, so the base network learns
        to act at every budget the adapter may allow, not only the ones it was run at: random
        feasible masks of uniform budgets (``base_mask_rule`` random), or the sandwich rule's budgets
        under pi_ms's masks for each row's observation (sandwich). (The critic scores (state, action)
        whatever ran: training the actor under another mask is sound.)"""
        share = self.mask_mix
        mask = minibatch["module_mask"]
        if share <= 0:
            return minibatch
        rows = torch.rand(mask.shape[0], generator=self.generator) < share
        n = int(rows.sum())
        if n == 0:
            return minibatch
        layers, modules = self.net.layers, self.net.modules
        k = torch.randint(layers, layers * modules + 1, (n,), generator=self.generator)
        if self.modec.base_mask_rule == "sandwich":
            rule = torch.randint(0, 3, (n,), generator=self.generator)  # largest, smallest, uniform
            k = torch.where(rule == 0, layers * modules, torch.where(rule == 1, layers, k))
            with torch.no_grad():  # pi_ms's logits for each row's own budget (budget j is L + j)
                logits = self.network.selector(minibatch["obs"][rows])[torch.arange(n), k - layers]
        else:
            logits = torch.rand(n, layers * modules, generator=self.generator)
        drawn = project(logits, k, layers, modules)
        mixed = mask.clone()
        mixed[rows] = drawn.reshape(n, layers, modules)
        return {**minibatch, "module_mask": mixed}

    # ---------------------------------------------------------------- pi_ims
    def _episodes(self, mask: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Each row's mask as a decision: (row, picked-before, action, k, left) per pick step."""
        batch = mask.shape[0]
        flat = mask.reshape(batch, -1)
        n = flat.shape[1]
        keys = torch.rand(batch, n, generator=self.generator).masked_fill(~flat, 2.0)
        order = keys.argsort(dim=1)  # the mask's modules in a random order, then the rest
        k = flat.sum(1)
        step = torch.arange(n).expand(batch, n)
        valid = step < k[:, None]
        rows = torch.arange(batch)[:, None].expand(batch, n)[valid]
        actions = order[valid]
        steps = step[valid]
        # the modules picked before each step: those earlier in the order
        position = torch.empty_like(order).scatter_(1, order, step)
        before = position[rows] < steps[:, None]
        return rows, before, actions, k[rows], k[rows] - steps

    def _soft_value(self, logits: Tensor, q1: Tensor, q2: Tensor, allowed: Tensor) -> Tensor:
        log_pi = torch.log_softmax(logits.masked_fill(~allowed, -torch.inf), -1)
        q = torch.minimum(q1, q2)
        pi = log_pi.exp()
        return (
            (pi * (q - self.modec.selector_alpha * log_pi.masked_fill(~allowed, 0.0)))
            .masked_fill(~allowed, 0.0)
            .sum(-1)
        )

    def _selector_update(self, minibatch: dict[str, Tensor]) -> dict[str, float]:
        """pi_ims's soft Q-learning step on each row's mask unrolled into one decision per pick
        (the extractor and the heads' feature part run once per observation, not per decision)."""
        obs, mask = minibatch["obs"], minibatch["module_mask"].reshape(minibatch["obs"].shape[0], -1)
        r_ims = minibatch["reward"] - self.modec.miss_penalty * minibatch["deadline_miss"].float()
        rows, before, actions, k, left = self._episodes(mask)
        n = before.shape[1]
        features = self.ims.extractor(obs)
        with torch.no_grad():
            after = before | F.one_hot(actions, n).bool()
            last = left == 1
            nxt = self.ims_target.heads(
                self.ims_target.observe(self.ims_target.extractor(obs)), rows, after, k, left - 1
            )
            allowed_next = self.ims_target.allowed(after, left - 1) | last[:, None]  # keep a valid row
            value_next = self._soft_value(nxt["actor"], nxt["q1"], nxt["q2"], allowed_next)
            target = torch.where(last, r_ims[rows], value_next)
        q = self.ims.heads(self.ims.observe(features, ("q1", "q2")), rows, before, k, left)
        q1, q2 = (q[name].gather(1, actions[:, None]).squeeze(1) for name in ("q1", "q2"))
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.ims_critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.ims_critic_opt.step()

        allowed = self.ims.allowed(before, left)
        features = features.detach()  # the actor's loss does not train the extractor
        logits = self.ims.heads(self.ims.observe(features, ("actor",)), rows, before, k, left)["actor"]
        log_pi = torch.log_softmax(logits.masked_fill(~allowed, -torch.inf), -1)
        pi = log_pi.exp()
        with torch.no_grad():
            q = self.ims.heads(self.ims.observe(features, ("q1", "q2")), rows, before, k, left)
            q_min = torch.minimum(q["q1"], q["q2"])
        safe_log_pi = log_pi.masked_fill(~allowed, 0.0)
        actor_loss = (pi * (self.modec.selector_alpha * safe_log_pi - q_min.masked_fill(~allowed, 0.0))).sum(-1).mean()
        self.ims_actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.ims_actor_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(
                list(self.ims_target.parameters()), list(self.ims.parameters()), self.modec.selector_tau
            )
            entropy = -(pi * safe_log_pi).sum(-1).mean()
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "entropy": entropy.item(),
            "r_ims": r_ims.mean().item(),
        }

    # ---------------------------------------------------------------- pi_ms
    def teacher_masks(self, obs: Tensor) -> Tensor:
        """pi_ims's greedy masks for every budget: (B, K, L*M) bool."""
        ks = self.network.selector.k
        rows = obs.repeat_interleave(len(ks), 0)
        masks = self.ims.greedy(rows, ks.repeat(obs.shape[0]))
        return masks.reshape(obs.shape[0], len(ks), -1)

    def _distill_update(self, obs: Tensor, target: Tensor | None = None) -> dict[str, float]:
        """One BCE step of pi_ms towards ``target`` masks (default: pi_ims's greedy masks for ``obs``)."""
        target = self.teacher_masks(obs) if target is None else target
        logits = self.network.selector(obs)
        loss = F.binary_cross_entropy_with_logits(logits, target.float())
        self.distill_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.distill_opt.step()
        with torch.no_grad():
            ks = self.network.selector.k.expand(obs.shape[0], -1)
            agreement = (project(logits, ks, self.net.layers, self.net.modules) == target).float().mean()
        return {"bce_loss": loss.item(), "agreement": agreement.item()}

    # ---------------------------------------------------------------- adapters
    def maintain(
        self, replay: ReplayBuffer, received_by_device: Mapping[str, int], background: bool = False
    ) -> dict[str, float]:
        """Fit the adapter of each device that has enough new samples; returns their figures."""
        if "adapter" not in self.modec.train:
            return {}
        return super().maintain(replay, received_by_device, background)

    def sampling(self) -> list[str]:
        return super().sampling() if "adapter" in self.modec.train else []

    def latest_samples(self, replay: ReplayBuffer, device: str) -> tuple[Tensor, Tensor]:
        """``device``'s latest ``adapter_samples`` rows: (modules per layer, decision latency ms)."""
        rows = device_rows(replay, device, self.modec.adapter_samples, ["module_mask"], latency_dtype=np.float32)
        masks = torch.from_numpy(rows["module_mask"]).reshape(-1, self.net.layers * self.net.modules)
        return layer_counts(masks, self.net.layers, self.net.modules), torch.from_numpy(rows["latency_ms"])

    def fit_adapter(self, device: str, counts: Tensor, latency_ms: Tensor) -> dict[str, float]:
        """Fit ``device``'s live adapter on (modules per layer, decision latency) samples, at once."""
        steps = self.adapter_fit_steps(device, counts, latency_ms, self.network.adapter(device), self.generator)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                figures: dict[str, float] = done.value
                break
        self.adapter_samples[device] = {"counts": counts.clone(), "latency_ms": latency_ms.clone()}
        return figures

    def adapter_fit_steps(
        self,
        device: str,
        counts: Tensor,
        latency_ms: Tensor,
        adapter: DeviceAdapter,
        generator: torch.Generator,
    ) -> Generator[float, None, dict[str, float]]:
        """Fit ``adapter`` on ``device``'s samples, its batches drawn by ``generator``, yielding the
        share done after each minibatch (the learner runs it in slices between its updates);
        returns the fit's figures."""
        scale = float(latency_ms.median()) or 1.0
        with torch.no_grad():
            adapter.scale_ms.fill_(scale)
        for layer in adapter.net:
            reset = getattr(layer, "reset_parameters", None)
            if reset is not None:
                reset()
        optimizer = torch.optim.Adam(adapter.net.parameters(), lr=self.modec.adapter_lr)
        target = latency_ms / scale
        n, epochs = len(target), self.modec.adapter_epochs
        for epoch in range(epochs):
            batches = torch.randperm(n, generator=generator).split(self.modec.adapter_batch)
            for k, batch in enumerate(batches):
                loss = F.mse_loss(adapter.net(counts[batch]).squeeze(-1), target[batch])
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                yield (epoch + (k + 1) / len(batches)) / epochs
        with torch.no_grad():
            predicted = adapter(counts)
            residual = latency_ms / predicted.clamp_min(1e-6) - 1
            margin = max(0.0, float(torch.quantile(residual, self.modec.adapter_quantile)))
            adapter.margin.fill_(margin)
            adapter.fitted.fill_(True)
            error = float((predicted - latency_ms).abs().mean())
        return {"abs_error_ms": error, "margin": margin}

    # ---------------------------------------------------------------- bookkeeping
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "sac": self.sac.state_dict(),  # the base network is SAC's actor
            "selector": self.network.selector.state_dict(),
            "adapters": self.network.adapters.state_dict(),
            "ims": self.ims.state_dict(),
            "ims_target": self.ims_target.state_dict(),
            "ims_critic_opt": self.ims_critic_opt.state_dict(),
            "ims_actor_opt": self.ims_actor_opt.state_dict(),
            "distill_opt": self.distill_opt.state_dict(),
            "generator": self.generator.get_state(),
            "fitter": self.fitter.state_dict(),
            "acting": self.acting.state_dict() if self.acting is not None else {},
            "adapter_samples": {d: dict(v) for d, v in self.adapter_samples.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])
        self.network.selector.load_state_dict(state["selector"])
        self.network.adapters.load_state_dict(state["adapters"])
        self.ims.load_state_dict(state["ims"])
        self.ims_target.load_state_dict(state["ims_target"])
        self.ims_critic_opt.load_state_dict(state["ims_critic_opt"])
        self.ims_actor_opt.load_state_dict(state["ims_actor_opt"])
        self.distill_opt.load_state_dict(state["distill_opt"])
        self.generator.set_state(state["generator"])
        self.fitter.load_state_dict(state["fitter"])
        if self.acting is not None:
            self.acting.load_state_dict(state["acting"])
        self.adapter_samples = {d: dict(v) for d, v in state["adapter_samples"].items()}

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.sac.config.model_dump(mode="json"),
            "modec": self.modec.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "adapters": {d: dict(v) for d, v in self.fitter.log.items()},
            "r_ims": f"task reward - {self.modec.miss_penalty} * deadline_miss",
            "base_masks": (
                f"executed, {self.mask_mix:g} of rows by the {self.modec.base_mask_rule} rule"
                if self.mask_mix > 0
                else "executed"
            ),
        }


FIGURES = {"base": SAC_FIGURES, "selector": SELECTOR_FIGURES, "distill": DISTILL_FIGURES, "adapter": ADAPTER_FIGURES}
__all__ = ["FIGURES", "ModecLearner"]
