"""DRNet's learner: SAC end to end through the gates, a usage penalty steered by dual ascent, and
each device's latency table fitted from its own samples.

One schedule, ``drnet`` (rate, minibatch and learning rates: ``--sac.*``), one update of:

* the critic: twin Q heads on the shared trunk (every conv branch open), regressed on
  r + gamma * (min target Q - alpha log pi) at the next observation's action, decided by the
  routers under the row's own constraint. This loss alone trains the trunk (stem, input nodes,
  conv branches) and the Q heads;
* the actor: the routers and the actor head, on each row's own decision under its constraint on
  its device (hard gates forward, straight-through backward), minimising

      alpha * log pi - min Q + (1 + |Q|) * usage_loss,
      usage_loss = [lambda * relu(request_ms - remaining_ms) + relu(remaining_ms - request_ms)] / constraint_ms

  where request_ms is what the routers' requested conv branches take by the device's latency
  table and remaining_ms what the row's constraint leaves them. This is DRNet's resource loss
  made deadline-aware: a FLOPs penalty alone would give a router no reason to use a budget it
  has, so a request is charged for the ms it asks beyond the budget (lambda each) and for the ms
  of the budget it leaves unused (1 each); its minimum asks for the budget's 1 / (1 + lambda)
  quantile. The factor (1 + |Q|, the minibatch's mean, held) keeps it in the units of the actor's
  loss as the values grow. A share ``random_gate_share`` of the rows runs random gates of any
  usage instead (the actor head then learns every usage; the routers only weight them), and rows
  from a device whose table is not fitted yet run the gates they ran;
* the temperature, as SAC's;
* lambda, the coefficient the seed does not give: a Lagrange multiplier for "the routers' request
  fits the constraint", by dual ascent in log space, log lambda += penalty_lr * (overshoot -
  overshoot_target), overshoot being the minibatch's share of rows (from fitted devices, feasible
  constraints) whose request does not fit. It starts at (1 - target) / target = 19, where the
  loss's minimum overshoots 5% of the budgets, and moves to where the routers' requests do. So
  the routers learn to ask for what fits 95% of the time; the guard closes the excess of the rest.

Latency tables are fitted outside the schedule (:meth:`DRNetLearner.maintain`,
:mod:`modec.policies.drnet.latency`).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from modec.imitation.config import LearningPlan
from modec.imitation.losses import bc_loss
from modec.learning.scheduled import ScheduledLearner
from modec.policies.base import EnvSpec
from modec.policies.drnet.config import DRNetConfig
from modec.policies.drnet.latency import LATENCY_FIGURES, BranchLatencyFitter
from modec.policies.drnet.networks import DRNetCritic, DRNetNetwork
from modec.policies.sac import SAC_FIGURES, acting_schedule, describe_learning
from modec.sac.config import SACConfig
from modec.sac.learning import sample_action

PENALTY_MIN = 1e-3
ROUTER_FIGURES: dict[str, tuple[str, str]] = {
    "usage": ("conv branch usage", "share of conv branches"),
    "overshoot": ("router requests that do not fit", "share of rows"),
    "usage_loss": ("usage loss", "ms off the budget / constraint"),
    "penalty_weight": ("usage penalty weight", "lambda"),
}
FIGURES = {"drnet": {**SAC_FIGURES, **ROUTER_FIGURES}, "adapter": LATENCY_FIGURES}


class DRNetLearner(ScheduledLearner[DRNetNetwork]):
    """All of DRNet's training, behind the PolicyLearner interface."""

    def __init__(
        self,
        env: EnvSpec,
        config: DRNetConfig,
        image_size: int,
        sac: SACConfig,
        seed: int,
        learning: LearningPlan | None = None,
    ) -> None:
        self.env, self.drnet, self.config, self.learning = env, config, sac, learning or LearningPlan()
        self.network = network = DRNetNetwork(env, config, image_size)
        self.generator = torch.Generator().manual_seed(seed)  # critic init, action noise, random gates
        self.critic = DRNetCritic(
            self.network.trunk, env.action_dim, sac.critic_hidden, self.generator, sac.critic_layernorm
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.target_entropy = sac.entropy_target(env.action_dim)
        self.log_alpha = torch.tensor(math.log(sac.init_alpha), requires_grad=True)
        self.log_penalty = torch.tensor(math.log(config.initial_penalty))
        actor = [*self.network.routers.parameters(), *self.network.head.parameters()]
        self.actor_optimizer = torch.optim.Adam(actor, lr=sac.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=sac.critic_lr, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=sac.alpha_lr, fused=True)
        self._critic_params: list[Tensor] = list(self.critic.parameters())
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.fitter = BranchLatencyFitter(
            self.network.latency, config.latency_samples, config.latency_quantile, config.latency_refit_every
        )
        # DAgger: the routers, the head and the trunk (no critic trains it then) regress on the labels
        self.regression = torch.optim.Adam(self.network.parameters(), lr=self.learning.imitation.lr, fused=True)
        columns = ("constraint_ms", "device_id", "branch_mask")
        if self.learning.dagger:
            schedule = acting_schedule(
                "drnet", sac, self.learning, columns, ("routers, actor head and trunk", "lambda")
            )
        else:
            schedule = acting_schedule(
                "drnet",
                sac,
                self.learning,
                columns,
                ("routers", "actor head", "trunk and Q heads", "log_alpha", "lambda"),
            )
        super().__init__(network, [(schedule, self._update)])

    def random_gates(self, rows: int) -> Tensor:
        """Gates of uniformly random usage, (rows, cells, n): k of n per cell, k uniform in 0..n."""
        cells, n = len(self.network.routers), self.network.n
        keys = torch.rand(rows, cells, n, generator=self.generator)
        k = torch.randint(0, n + 1, (rows, cells, 1), generator=self.generator)
        return keys.argsort(-1).argsort(-1) < k

    def _update(self, minibatch: dict[str, Tensor]) -> dict[str, float]:
        """One update in the run's learning mode: SAC's (critic, actor through the gates plus the
        usage penalty, temperature; with the BC term under ``sac-bc``) or DAgger's (the routers,
        head and trunk regress on the expert's action through the gates, plus the usage penalty;
        no critic); then lambda by dual ascent (module doc)."""
        constraint, executed = minibatch["constraint_ms"], minibatch["branch_mask"]
        device = minibatch["device_id"].long()
        unfitted = ~self.network.latency.fitted[device]  # these rows keep the gates they ran
        obs = minibatch["obs"]
        if self.learning.dagger:
            mixed, override = self._gates(executed)
            mean, _, routes = self.network.route_rows(obs, constraint, device, override, unfitted | mixed)
            usage_loss, overshoot, penalty, judged = self._usage(routes, constraint)
            bc = bc_loss(mean, minibatch["expert_action"])
            loss = bc + usage_loss
            self.regression.zero_grad(set_to_none=True)
            loss.backward()
            self.regression.step()
            self._dual_step(overshoot, judged)
            with torch.no_grad():
                stats = torch.stack([bc, routes.usage.mean(), overshoot, usage_loss, penalty]).tolist()
            return dict(zip(("bc_loss", *ROUTER_FIGURES), stats, strict=True))
        alpha = self.log_alpha.detach().exp()
        features, q, critic_loss = self._critic_step(minibatch, alpha, unfitted)

        # Actor (routers and head, through the gates) plus the usage penalty.
        mixed, override = self._gates(executed)
        mean, log_std, routes = self.network.route_rows(obs, constraint, device, override, unfitted | mixed, True)
        new_action, log_prob = sample_action(mean, log_std, self.generator)
        self.critic.q.requires_grad_(False)  # the Q heads judge the new action on this update's trunk features
        q_new = torch.amin(self.critic.q(features.detach(), new_action), dim=0)
        self.critic.q.requires_grad_(True)
        usage_loss, overshoot, penalty, judged = self._usage(routes, constraint)
        scale = 1 + q_new.detach().abs().mean()  # in the actor loss's own units, as the values grow
        actor_loss = (alpha * log_prob - q_new).mean() + scale * usage_loss
        weight = self.learning.sac_bc_weight(self.done("drnet") / self.schedules[0].ratio)
        bc_term: Tensor | None = None
        if weight > 0:
            bc_term = bc_loss(mean, minibatch["expert_action"])
            actor_loss = actor_loss + weight * scale * bc_term
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()

        # Temperature, as SAC's; then lambda by dual ascent on the share of requests that overshoot.
        mean_log_prob = log_prob.detach().mean()
        alpha_loss = -self.log_alpha * (mean_log_prob + self.target_entropy)
        self.alpha_optimizer.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optimizer.step()
        self._dual_step(overshoot, judged)
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.config.tau)
            stats = torch.stack(
                [critic_loss, actor_loss, alpha_loss, alpha, -mean_log_prob, q.mean()]
                + [routes.usage.mean(), overshoot, usage_loss, penalty]
            ).tolist()
        names = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", *ROUTER_FIGURES)
        figures = dict(zip(names, stats, strict=True))
        if bc_term is not None:
            figures.update(bc_loss=bc_term.item(), bc_weight=weight)
        return figures

    def _gates(self, executed: Tensor) -> tuple[Tensor, Tensor]:
        """Which rows run random gates of any usage (``random_gate_share``), and every row's gates to run."""
        mixed = torch.rand(len(executed), generator=self.generator) < self.drnet.random_gate_share
        return mixed, torch.where(mixed[:, None, None], self.random_gates(len(executed)), executed)

    def _critic_step(
        self, minibatch: dict[str, Tensor], alpha: Tensor, unfitted: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Critic (and the trunk): r + gamma * (min target Q - alpha log pi) at the next action."""
        obs, action, next_obs = minibatch["obs"], minibatch["action"], minibatch["next_obs"]
        reward, terminated = minibatch["reward"], minibatch["terminated"]
        constraint, executed = minibatch["constraint_ms"], minibatch["branch_mask"]
        device = minibatch["device_id"].long()
        with torch.no_grad():
            mean, log_std, _ = self.network.route_rows(next_obs, constraint, device, executed, unfitted)
            next_action, next_log_prob = sample_action(mean, log_std, self.generator)
            next_q = torch.amin(self.critic_target(next_obs, next_action), dim=0)
            next_value = (next_q - alpha * next_log_prob).masked_fill_(terminated, 0.0)
            q_target = reward + self.config.gamma * next_value
        features = self.network.trunk.full(obs)
        q = self.critic.q(features, action)
        critic_loss = F.mse_loss(q, q_target.expand_as(q), reduction="sum") / len(obs)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        return features, q, critic_loss

    def _usage(self, routes: Any, constraint: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """The usage loss of the routers' requests, the share that overshoots, lambda, and the rows judged."""
        judged = torch.isfinite(routes.remaining_ms) & (routes.remaining_ms >= 0)  # fitted, feasible
        remaining = torch.where(judged, routes.remaining_ms, 0.0)
        gap = (routes.request_ms - remaining) / constraint.clamp_min(1e-3)  # > 0: over the budget
        penalty = self.log_penalty.exp()
        pinball = torch.where(gap > 0, penalty * gap, -gap)
        judged_rows = judged.sum().clamp_min(1)
        usage_loss = torch.where(judged, pinball, 0.0).sum() / judged_rows
        with torch.no_grad():
            overshoot = ((routes.request_ms > remaining) & judged).sum() / judged_rows
        return usage_loss, overshoot, penalty, judged

    def _dual_step(self, overshoot: Tensor, judged: Tensor) -> None:
        """log lambda += penalty_lr * (overshoot - overshoot_target), clipped (when any row was judged)."""
        with torch.no_grad():
            if bool(judged.any()):
                step = self.drnet.penalty_lr * (overshoot - self.drnet.overshoot_target)
                bounds = (math.log(PENALTY_MIN), math.log(self.drnet.penalty_max))
                self.log_penalty.add_(step).clamp_(*bounds)

    # ---------------------------------------------------------------- latency tables
    # ---------------------------------------------------------------- bookkeeping
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "network": self.network.state_dict(),
            "critic_q": self.critic.q.state_dict(),  # its trunk is the network's, saved once
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "log_penalty": self.log_penalty.clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "regression": self.regression.state_dict(),
            "generator": self.generator.get_state(),
            "fitter": self.fitter.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.network.load_state_dict(state["network"])
        self.critic.q.load_state_dict(state["critic_q"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
            self.log_penalty.copy_(state["log_penalty"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.regression.load_state_dict(state["regression"])
        self.generator.set_state(state["generator"])
        self.fitter.load_state_dict(state["fitter"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.config.model_dump(mode="json"),
            "drnet": self.drnet.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "latency_tables": {d: dict(v) for d, v in self.fitter.log.items()},
            "usage_loss": {
                "lambda": round(math.exp(float(self.log_penalty)), 6),
                "rule": "(1 + |Q|) * [lambda * relu(request_ms - remaining_ms) + relu(remaining_ms - request_ms)]"
                f" / constraint_ms, lambda by dual ascent to {self.drnet.overshoot_target:g} overshoot",
            },
            "optimisers": {
                "actor (routers, head)": f"Adam(lr={self.config.actor_lr}, fused)",
                "critic (trunk, Q heads)": f"Adam(lr={self.config.critic_lr}, fused)",
                "log_alpha": f"Adam(lr={self.config.alpha_lr}, fused)",
            },
        }


__all__ = ["FIGURES", "ROUTER_FIGURES", "DRNetLearner"]
