"""Soft actor-critic: twin Q, soft target updates and a learned temperature, one update at a time.

Reads like CleanRL's ``sac_continuous_action.py``, with one difference of order: the critic,
actor and temperature losses are all taken from the networks as they are before the update, and
one backward pass and one optimiser step apply all three (the order of the authors' own
softlearning and of rlkit; CleanRL and SB3 step the critic first and let the actor read the
stepped critic). The actor's loss reads the critic through detached copies of its parameters,
so it moves only the actor, and the critic's loss only the critic.

On this CPU a small update is bound by how many ops it dispatches more than by arithmetic: so the
two Q-networks are one batched network, one fused Adam step covers every parameter (a parameter
group each for actor, critic and temperature, with their own learning rates), and the small ops
are kept few. ``python -m services.bench.sac --sb3-python ...`` times it beside Stable-Baselines3.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call

from modec.errors import ConfigError
from modec.imitation.losses import bc_loss
from modec.sac.adam import GroupAdam
from modec.sac.config import SACConfig

SAC_COLUMNS = ("obs", "action", "reward", "next_obs", "terminated")
"""The replay columns an update reads (``SAC.update``'s minibatch)."""
LOG_2 = math.log(2.0)
HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def sample_action(mean: Tensor, log_std: Tensor, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Draw ``tanh(mean + std * noise)`` and its log-probability, summed over the last dim.

    ``mean`` and ``log_std`` are the actor's raw (pre-tanh) outputs, shape (..., action_dim);
    actions lie in (-1, 1). The log-probability includes the tanh change of variables.
    """
    noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
    pre_tanh = torch.addcmul(mean, log_std.exp(), noise)
    action = torch.tanh(pre_tanh)
    # log N(pre_tanh; mean, std) - log(1 - tanh(pre_tanh)^2), the latter written in the stable form
    # log(1 - tanh(x)^2) = 2 * (log 2 - x - softplus(-2x)).
    log_det = 2.0 * (LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))
    log_prob = (-0.5 * noise.square() - log_std - log_det).sum(-1) - HALF_LOG_2PI * mean.shape[-1]
    return action, log_prob


class TwinCritic(nn.Module):
    """Two Q-networks evaluated as one: each layer's weight has a leading dim of 2, one per Q."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: Sequence[int],
        generator: torch.Generator | None = None,
        layernorm: bool = False,
    ) -> None:
        super().__init__()
        sizes = [obs_dim + action_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)  # the uniform range nn.Linear initialises with
            weight = torch.empty(2, fan_in, fan_out).uniform_(-bound, bound, generator=generator)
            bias = torch.empty(2, 1, fan_out).uniform_(-bound, bound, generator=generator)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))
        # LayerNorm after each hidden layer, its gain and shift per Q-network
        self.norm_gains = nn.ParameterList([nn.Parameter(torch.ones(2, 1, w)) for w in hidden] if layernorm else [])
        self.norm_shifts = nn.ParameterList([nn.Parameter(torch.zeros(2, 1, w)) for w in hidden] if layernorm else [])

    def forward(self, obs: Tensor, action: Tensor, frozen: bool = False) -> Tensor:
        """Both Q-values, shape (2, batch). ``frozen``: through detached parameters (gradients
        reach the inputs, never the critic)."""
        weights: nn.ParameterList | list[Tensor] = self.weights
        biases: nn.ParameterList | list[Tensor] = self.biases
        gains: list[Tensor] = list(self.norm_gains)
        shifts: list[Tensor] = list(self.norm_shifts)
        if frozen:
            weights, biases = [w.detach() for w in weights], [b.detach() for b in biases]
            gains, shifts = [g.detach() for g in gains], [s.detach() for s in shifts]
        x = torch.cat([obs, action], dim=-1).expand(2, -1, -1)
        last = len(weights) - 1
        for i, (weight, bias) in enumerate(zip(weights, biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                if gains:
                    x = torch.addcmul(shifts[i], F.layer_norm(x, x.shape[-1:]), gains[i])
                x = torch.relu(x)
        return x.squeeze(-1)


class SAC:
    """The learner's maths: owns the critic, its target, the temperature and the optimisers.

    ``actor(obs) -> (mean, log_std)`` is owned by the caller (it is also what gets published);
    SAC only optimises it.
    """

    def __init__(
        self,
        actor: nn.Module,
        obs_dim: int,
        action_dim: int,
        config: SACConfig,
        seed: int,
        condition: str | None = None,
        critic: nn.Module | None = None,
        n_tasks: int = 1,
    ) -> None:
        self.actor = actor
        # a minibatch column the actor takes as its second input, e.g. each row's module mask
        self.condition = condition
        self.config = config
        self.target_entropy = config.entropy_target(action_dim)
        self.generator = torch.Generator().manual_seed(seed)  # critic init and action noise
        # ``critic(obs, action) -> (2, B)``: twin MLPs on the state unless given (pixels: conv trunks)
        self.critic = (
            critic
            if critic is not None
            else TwinCritic(obs_dim, action_dim, config.critic_hidden, self.generator, config.critic_layernorm)
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # one temperature, or one per task (MT-SAC): a row's is its task's (the replay's task_id)
        self.per_task = config.alpha_per_task and n_tasks > 1
        shape = (n_tasks,) if self.per_task else ()
        self.log_alpha = torch.full(shape, math.log(config.init_alpha), requires_grad=True)
        # One Adam over three groups, stepped by the fused kernel directly (modec.sac.adam).
        groups = [
            {"name": "actor", "params": list(actor.parameters()), "lr": config.actor_lr},
            {"name": "critic", "params": list(self.critic.parameters()), "lr": config.critic_lr},
            {"name": "log_alpha", "params": [self.log_alpha], "lr": config.alpha_lr},
        ]
        self.optimizer = GroupAdam(groups)
        self._critic_params: list[Tensor] = list(self.critic.parameters())
        self._target_params: list[Tensor] = list(self.critic_target.parameters())
        self.num_updates = 0

    @property
    def alpha(self) -> float:
        """The temperature (the mean over tasks when there is one per task)."""
        return float(self.log_alpha.detach().exp().mean())

    def _frozen_q(self, obs: Tensor, action: Tensor) -> Tensor:
        """The critic's (2, B) Q-values through detached parameters: gradients reach ``action``."""
        if isinstance(self.critic, TwinCritic):
            return self.critic(obs, action, frozen=True)
        detached = {name: p.detach() for name, p in self.critic.named_parameters()}
        return functional_call(self.critic, detached, (obs, action))

    def update(self, minibatch: dict[str, Tensor], bc_weight: float = 0.0) -> dict[str, float]:
        """One gradient step of critic, actor and temperature, then the soft target update.

        ``minibatch``: obs (B, obs_dim), action (B, action_dim), reward (B,), next_obs, and
        terminated (B,) bool, plus the ``condition`` column when there is one. Only
        ``terminated`` cuts bootstrapping; truncation must not.
        ``bc_weight`` > 0 (SAC+BC, :mod:`modec.imitation`): the actor's loss adds ``bc_weight``
        x (1 + the minibatch's mean |Q|) x :func:`~modec.imitation.losses.bc_loss` of its mean action
        against the minibatch's ``expert_action`` (TD3+BC's scaling: the two terms in one unit).
        Returns critic_loss, actor_loss, alpha_loss, alpha (the value this update used),
        entropy (-mean log pi of the fresh actions) and q_mean (and bc_loss with a BC term).
        """
        obs, action, next_obs = minibatch["obs"], minibatch["action"], minibatch["next_obs"]
        reward, terminated = minibatch["reward"], minibatch["terminated"]
        extra = () if self.condition is None else (minibatch[self.condition],)
        if reward.dim() != 1 or terminated.shape != reward.shape:
            raise ValueError(f"reward {reward.shape} and terminated {terminated.shape} must be (B,)")
        log_alpha = self.log_alpha[minibatch["task_id"].long()] if self.per_task else self.log_alpha
        alpha = log_alpha.detach().exp()  # a scalar, or each row's task's

        # Critic: regress both Qs on r + gamma * (min target Q - alpha log pi) at a fresh action.
        with torch.no_grad():
            # the next step's own condition is unknown here: its row's (a mask changes slowly)
            next_mean, next_log_std = self.actor(next_obs, *extra)
            next_action, next_log_prob = sample_action(next_mean, next_log_std, self.generator)
            next_q = torch.amin(self.critic_target(next_obs, next_action), dim=0)
            next_value = (next_q - alpha * next_log_prob).masked_fill_(terminated, 0.0)
            q_target = reward + self.config.gamma * next_value
        q = self.critic(obs, action)
        # Sum over the two Qs of each one's mean squared error (CleanRL's qf1_loss + qf2_loss).
        critic_loss = F.mse_loss(q, q_target.expand_as(q), reduction="sum") / len(obs)

        # Actor: maximise min Q - alpha log pi at a fresh action; the critic's parameters are
        # read detached, so this loss moves the actor only.
        mean, log_std = self.actor(obs, *extra)
        new_action, log_prob = sample_action(mean, log_std, self.generator)
        q_new = torch.amin(self._frozen_q(obs, new_action), dim=0)
        actor_loss = (alpha * log_prob - q_new).mean()
        bc = None
        if bc_weight > 0:
            bc = bc_loss(mean, minibatch["expert_action"])
            actor_loss = actor_loss + bc_weight * (1 + q_new.detach().abs().mean()) * bc

        # Temperature: raise alpha while the entropy is below target, lower it while above.
        mean_log_prob = log_prob.detach().mean()
        if self.per_task:  # each task's temperature by its own rows' entropy
            alpha_loss = (-log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        else:
            alpha_loss = -self.log_alpha * (mean_log_prob + self.target_entropy)

        # Each loss reaches only its own parameters, so one backward gives every group its gradient.
        self.optimizer.zero_grad()
        (critic_loss + actor_loss + alpha_loss).backward()
        self.optimizer.step()

        # Target critic: theta' <- theta' + tau * (theta - theta'), all tensors in one op.
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.config.tau)
        self.num_updates += 1

        with torch.no_grad():  # one stack and one tolist instead of six .item() calls
            figures = [
                critic_loss,
                actor_loss,
                alpha_loss,
                alpha.mean(),
                -mean_log_prob,
                q.mean(),
                *([bc] if bc is not None else []),
            ]
            stats = torch.stack(figures).tolist()
        names = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", "bc_loss")
        return dict(zip(names, stats, strict=False))

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly: networks, temperature, optimisers, noise RNG."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` returned (possibly after a checkpoint round trip)."""
        if "optimizer" not in state:
            raise ConfigError(
                "this SAC state has one optimiser per network (written by modec before one Adam covered "
                "all three); resume it with that modec, or start afresh (another --out or --no-resume)"
            )
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
