"""RL-AA's learner: the low-level policies by SAC with the depth as the actor's condition, the
high-level policy by discrete soft actor-critic over the depths, and each device's depth latency
table from that device's own samples.

Schedules (rates per env step received):

* ``low``: SAC on obs, action, reward, next_obs, terminated and each row's executed depth
  (``depth_option``, the actor's condition: the row's own low-level policy is trained). A share
  ``depth_mix`` of the rows is trained at a uniformly drawn depth instead, so every depth acts
  well, also those the high-level policy rarely picks. One twin critic (``make_critic``: MLPs on
  the state, Table A.2's conv trunks on pixels) serves every depth: Q(s, a) scores an action
  whichever depth computed it (the environment never sees the depth), so every row trains it, and
  it never runs on the device, so a per-depth critic would buy nothing but a quarter of the data
  per head. Rate and minibatch: ``--sac.*``.
* ``high``: discrete SAC over the D depths on

      R_high = r - efficiency * latency_us - miss_penalty * deadline_miss

  where r is the task reward of the step the depth decided, latency_us the step's charged decision
  latency in microseconds (high-level policy and low-level network) and deadline_miss whether it
  missed. With the seed's 3e-5 per microsecond, depth 4 on Orin (about 10.6 ms) costs 0.32 and
  depth 1 (3.6 ms) 0.11 per step against Meta-World's r in [0, 10]: latency decides between depths
  that act about as well, and gives way where a deeper one earns about 0.2 more reward per step.
  The policy's inputs are the observation and :func:`depth_features` of the row's constraint under
  the row's device's current latency table (rows from before a refit are relabelled); the next
  state's constraint is not in the row, so its own is used (as SAC uses the row's depth for the
  next action). Table A.11's "temperature 1" is read as the target update rate (``high_tau``: a
  hard copy every update, as MoDeC's pi_ims). The entropy temperature is learned as SAC's, from
  ``high_init_alpha``, towards a per-row target entropy of ``high_entropy`` x log(number of
  depths that fit): a fixed one either swamps the latency term or, below the critic's noise (Q
  is a return of about r / (1 - gamma)), lets the policy settle on one depth before the critic
  can tell the depths apart. The critic's Q-heads share the actor's extractor, which the critic
  loss trains. With ``fit_mask`` the policy, its value and its loss range over the depths whose
  bound fits.

The latency table is fitted outside the schedules (:meth:`RLAALearner.maintain`) by a
:class:`~modec.policies.choices.ChoiceFitter`: as soon as a device has ``latency_samples`` rows,
again after every ``latency_refit_every`` new ones; each depth's bound is the ``latency_quantile``
of that device's latest samples of it.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modec.emulation.devices import PROFILES
from modec.imitation.config import LearningPlan
from modec.learning.schedule import Schedule, after_sac
from modec.learning.scheduled import ScheduledLearner
from modec.policies.base import EnvSpec
from modec.policies.choices import ChoiceFitter
from modec.policies.rlaa.config import RLAAConfig
from modec.policies.rlaa.networks import HighLevelCritic, RLAANetwork, allowed_depths, depth_features
from modec.policies.sac import SAC_FIGURES, ActingUpdate, acting_schedule, describe_learning, make_critic
from modec.sac.config import SACConfig
from modec.sac.learning import SAC
from modec.topology import ModularNetConfig
from modec.transitions import LATENCY_COLUMNS

HIGH_COLUMNS = (
    "obs",
    "next_obs",
    "reward",
    "terminated",
    "constraint_ms",
    "depth_option",
    "deadline_miss",
    "device_id",
    *LATENCY_COLUMNS,
)
HIGH_FIGURES: dict[str, tuple[str, str]] = {
    "critic_loss": ("high-level critic loss", "R_high^2"),
    "actor_loss": ("high-level actor loss", "alpha*log pi - Q"),
    "entropy": ("high-level entropy", "nats"),
    "alpha": ("high-level temperature", "alpha"),
    "r_high": ("high-level reward", "R_high"),
    "mean_depth": ("high-level mean depth", "depth"),
}
TABLE_FIGURES: dict[str, tuple[str, str]] = {
    f"{device}_largest_bound_ms": ("depth latency bound, full network", "ms") for device in PROFILES
}


class RLAALearner(ScheduledLearner[RLAANetwork]):
    """All of RL-AA's training, behind the PolicyLearner interface."""

    def __init__(
        self,
        env: EnvSpec,
        net: ModularNetConfig,
        sac: SACConfig,
        rlaa: RLAAConfig,
        seed: int,
        learning: LearningPlan | None = None,
    ) -> None:
        self.env, self.rlaa, self.learning = env, rlaa, learning or LearningPlan()
        network = RLAANetwork(env, rlaa)
        critic_config = sac if rlaa.critic_hidden is None else sac.replace(critic_hidden=rlaa.critic_hidden)
        self.sac = SAC(
            network.low,
            env.obs_dim,
            env.action_dim,
            critic_config,
            seed=seed,
            condition="depth_option",
            critic=make_critic(env, critic_config),
            n_tasks=env.n_tasks,
        )
        high = network.high
        self.high_critic = HighLevelCritic(high.extractor.out_dim, rlaa)
        # the target: the extractor and the Q-heads together, as the critic loss trains them
        self.high_target = copy.deepcopy(nn.ModuleDict({"extractor": high.extractor, "critic": self.high_critic}))
        self.high_target.requires_grad_(False)
        self.high_critic_opt = torch.optim.Adam(
            [*high.extractor.parameters(), *self.high_critic.parameters()], lr=rlaa.high_lr, fused=True
        )
        self.high_actor_opt = torch.optim.Adam(high.actor.parameters(), lr=rlaa.high_lr, fused=True)
        self.high_log_alpha = torch.tensor(math.log(rlaa.high_init_alpha), requires_grad=True)
        self.high_alpha_opt = torch.optim.Adam([self.high_log_alpha], lr=rlaa.high_lr, fused=True)
        self.gamma = sac.gamma
        self.fitter = ChoiceFitter(
            network.latency, "depth_option", rlaa.latency_samples, rlaa.latency_quantile, rlaa.latency_refit_every
        )
        self.generator = torch.Generator().manual_seed(seed + 1)
        high_schedule = Schedule(
            "high",
            rlaa.high_ratio,
            rlaa.high_batch,
            after_sac(sac, rlaa.high_batch),
            HIGH_COLUMNS,
            ("high-level actor", "high-level critics"),
        )
        low = acting_schedule("low", sac, self.learning, ("depth_option",), ("low-level actor", "critic", "log_alpha"))
        # SAC trains a share of rows at other depths; DAgger regresses every depth on every row's label
        self.acting = ActingUpdate(
            self.sac, self.learning, low, lambda: self.done("low"), self.mix_depths, means=self.every_depths_means
        )
        super().__init__(network, [(low, self.acting), (high_schedule, self.high_update)])

    def every_depths_means(self, minibatch: dict[str, Tensor]) -> Tensor:
        """Each low-level policy's pre-tanh mean for every row: (depths, B, action_dim)."""
        obs = minibatch["obs"]
        depth = torch.zeros(obs.shape[0], dtype=minibatch["depth_option"].dtype)
        return torch.stack([self.network.low(obs, depth + d)[0] for d in range(self.rlaa.depths)])

    def mix_depths(self, minibatch: dict[str, Tensor]) -> dict[str, Tensor]:
        """A share ``depth_mix`` of the rows at a uniformly drawn depth (a new dict; the rest unchanged).
        (The critic scores (state, action) whatever depth ran: training another depth's actor is sound.)"""
        depth = minibatch["depth_option"]
        rows = torch.rand(depth.shape[0], generator=self.generator) < self.rlaa.depth_mix
        drawn = torch.randint(0, self.rlaa.depths, depth.shape, generator=self.generator, dtype=depth.dtype)
        return {**minibatch, "depth_option": torch.where(rows, drawn, depth)}

    # ---------------------------------------------------------------- high level
    def inputs(self, constraint_ms: Tensor, device_id: Tensor) -> tuple[Tensor, Tensor]:
        """Rows' depth features and allowed depths under each row's device's current table."""
        table = self.network.latency
        rows = device_id.long()
        bounds, fitted = table.bound_ms[rows], table.fitted[rows]
        features = depth_features(bounds, constraint_ms)
        if not self.rlaa.fit_mask:
            return features, torch.ones_like(features, dtype=torch.bool)
        return features, allowed_depths(bounds, constraint_ms, fitted)

    def r_high(self, minibatch: dict[str, Tensor]) -> Tensor:
        """R_high = r - efficiency * decision latency (us) - miss_penalty * deadline_miss."""
        latency_ms = sum(minibatch[c] for c in LATENCY_COLUMNS)
        miss = minibatch["deadline_miss"].float()
        return minibatch["reward"] - self.rlaa.efficiency * 1e3 * latency_ms - self.rlaa.miss_penalty * miss

    def _policy(self, x: Tensor, allowed: Tensor) -> tuple[Tensor, Tensor]:
        """pi and log pi over the allowed depths (log pi 0 where not allowed, so sums stay finite)."""
        log_pi = torch.log_softmax(self.network.high.actor(x).masked_fill(~allowed, -torch.inf), -1)
        return log_pi.exp(), log_pi.masked_fill(~allowed, 0.0)

    def high_update(self, minibatch: dict[str, Tensor]) -> dict[str, float]:
        high, alpha = self.network.high, self.high_log_alpha.detach().exp()
        obs, depth = minibatch["obs"], minibatch["depth_option"].long()
        features, allowed = self.inputs(minibatch["constraint_ms"], minibatch["device_id"])
        r_high = self.r_high(minibatch)
        with torch.no_grad():
            next_obs = minibatch["next_obs"]
            pi_next, log_pi_next = self._policy(torch.cat([high.extractor(next_obs), features], 1), allowed)
            q_next = self.high_target["critic"](self.high_target["extractor"](next_obs), features).amin(0)
            value_next = (pi_next * (q_next.masked_fill(~allowed, 0.0) - alpha * log_pi_next)).sum(-1)
            target = r_high + self.gamma * value_next.masked_fill(minibatch["terminated"], 0.0)
        extracted = high.extractor(obs)
        q = self.high_critic(extracted, features).gather(2, depth.expand(2, -1).unsqueeze(-1)).squeeze(-1)
        critic_loss = F.mse_loss(q, target.expand_as(q), reduction="sum") / len(obs)
        self.high_critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.high_critic_opt.step()

        x = torch.cat([extracted.detach(), features], 1)
        pi, log_pi = self._policy(x, allowed)
        with torch.no_grad():
            q_all = self.high_critic(extracted.detach(), features).amin(0).masked_fill(~allowed, 0.0)
        actor_loss = (pi * (alpha * log_pi - q_all)).sum(-1).mean()
        self.high_actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.high_actor_opt.step()

        # temperature: up while a row's entropy is below its target, down while above
        with torch.no_grad():
            entropy = -(pi * log_pi).sum(-1)
            target_entropy = self.rlaa.high_entropy * allowed.sum(-1).float().log()
        alpha_loss = (self.high_log_alpha * (entropy - target_entropy)).mean()
        self.high_alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.high_alpha_opt.step()
        with torch.no_grad():
            online: list[Tensor] = [*high.extractor.parameters(), *self.high_critic.parameters()]
            torch._foreach_lerp_(list(self.high_target.parameters()), online, self.rlaa.high_tau)
            mean_depth = (pi * torch.arange(1, self.rlaa.depths + 1)).sum(-1).mean()
        return {
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "alpha": alpha.item(),
            "entropy": entropy.mean().item(),
            "r_high": r_high.mean().item(),
            "mean_depth": mean_depth.item(),
        }

    # ---------------------------------------------------------------- latency table
    # ---------------------------------------------------------------- bookkeeping
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "sac": self.sac.state_dict(),  # the low-level network is SAC's actor
            "high": self.network.high.state_dict(),
            "high_critic": self.high_critic.state_dict(),
            "high_target": self.high_target.state_dict(),
            "high_critic_opt": self.high_critic_opt.state_dict(),
            "high_actor_opt": self.high_actor_opt.state_dict(),
            "high_log_alpha": self.high_log_alpha.detach().clone(),
            "high_alpha_opt": self.high_alpha_opt.state_dict(),
            "latency": self.network.latency.state_dict(),
            "fitter": self.fitter.state_dict(),
            "generator": self.generator.get_state(),
            "acting": self.acting.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])
        self.network.high.load_state_dict(state["high"])
        self.high_critic.load_state_dict(state["high_critic"])
        self.high_target.load_state_dict(state["high_target"])
        self.high_critic_opt.load_state_dict(state["high_critic_opt"])
        self.high_actor_opt.load_state_dict(state["high_actor_opt"])
        with torch.no_grad():
            self.high_log_alpha.copy_(state["high_log_alpha"])
        self.high_alpha_opt.load_state_dict(state["high_alpha_opt"])
        self.network.latency.load_state_dict(state["latency"])
        self.fitter.load_state_dict(state["fitter"])
        self.generator.set_state(state["generator"])
        self.acting.load_state_dict(state["acting"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.sac.config.model_dump(mode="json"),
            "rlaa": self.rlaa.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "latency_tables": {d: dict(v) for d, v in self.fitter.log.items()},
            "r_high": f"task reward - {self.rlaa.efficiency} * latency_us - {self.rlaa.miss_penalty} * deadline_miss",
        }


FIGURES = {"low": SAC_FIGURES, "high": HIGH_FIGURES, "adapter": TABLE_FIGURES}
__all__ = ["FIGURES", "HIGH_COLUMNS", "RLAALearner"]
