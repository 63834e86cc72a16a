"""Soft actor-critic: twin Q, soft target updates and a learned temperature, one update at a time.

Follows CleanRL's ``sac_continuous_action.py``. On this CPU an update is bound by how many ops it
dispatches, not by arithmetic, so the two Q-networks are one batched network, the optimisers are
fused, and the small ops are kept few.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modec.sac.config import SACConfig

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

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """Both Q-values, shape (2, batch)."""
        x = torch.cat([obs, action], dim=-1).expand(2, -1, -1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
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
    ) -> None:
        self.actor = actor
        # a minibatch column the actor takes as its second input, e.g. each row's module mask
        self.condition = condition
        self.config = config
        self.target_entropy = config.entropy_target(action_dim)
        self.generator = torch.Generator().manual_seed(seed)  # critic init and action noise
        # ``critic(obs, action) -> (2, B)``: twin MLPs on the state unless given (pixels: conv trunks)
        self.critic = (
            critic if critic is not None else TwinCritic(obs_dim, action_dim, config.critic_hidden, self.generator)
        )
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(config.init_alpha), requires_grad=True)
        # fused=True is valid on CPU and measured ~2.5x faster than foreach for these tensors.
        self.actor_optimizer = torch.optim.Adam(actor.parameters(), lr=config.actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr, fused=True)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self.num_updates = 0

    @property
    def alpha(self) -> float:
        return math.exp(self.log_alpha.item())

    def update(self, minibatch: dict[str, Tensor]) -> dict[str, float]:
        """One gradient step of critic, actor and temperature, then the soft target update.

        ``minibatch``: obs (B, obs_dim), action (B, action_dim), reward (B,), next_obs, and
        terminated (B,) bool, plus the ``condition`` column when there is one. Only
        ``terminated`` cuts bootstrapping; truncation must not.
        Returns critic_loss, actor_loss, alpha_loss, alpha (the value this update used),
        entropy (-mean log pi of the fresh actions) and q_mean.
        """
        obs, action, next_obs = minibatch["obs"], minibatch["action"], minibatch["next_obs"]
        reward, terminated = minibatch["reward"], minibatch["terminated"]
        extra = () if self.condition is None else (minibatch[self.condition],)
        if reward.dim() != 1 or terminated.shape != reward.shape:
            raise ValueError(f"reward {reward.shape} and terminated {terminated.shape} must be (B,)")
        alpha = self.log_alpha.detach().exp()

        # Critic: regress both Qs on r + gamma * (min target Q - alpha log pi) at a fresh action.
        with torch.no_grad():
            # the next step's own condition is unknown here: its row's (a mask changes slowly)
            next_action, next_log_prob = sample_action(*self.actor(next_obs, *extra), self.generator)
            next_q = torch.amin(self.critic_target(next_obs, next_action), dim=0)
            next_value = (next_q - alpha * next_log_prob).masked_fill_(terminated, 0.0)
            q_target = reward + self.config.gamma * next_value
        q = self.critic(obs, action)
        # Sum over the two Qs of each one's mean squared error (CleanRL's qf1_loss + qf2_loss).
        critic_loss = F.mse_loss(q, q_target.expand_as(q), reduction="sum") / len(obs)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        # Actor: maximise min Q - alpha log pi at a fresh action, with the critic held fixed.
        mean, log_std = self.actor(obs, *extra)
        new_action, log_prob = sample_action(mean, log_std, self.generator)
        self.critic.requires_grad_(False)  # no critic weight gradients: fewer ops in backward
        q_new = torch.amin(self.critic(obs, new_action), dim=0)
        self.critic.requires_grad_(True)
        actor_loss = (alpha * log_prob - q_new).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()

        # Temperature: raise alpha while the entropy is below target, lower it while above.
        mean_log_prob = log_prob.detach().mean()
        alpha_loss = -self.log_alpha * (mean_log_prob + self.target_entropy)
        self.alpha_optimizer.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optimizer.step()

        # Target critic: theta' <- theta' + tau * (theta - theta'), all tensors in one op.
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.config.tau)
        self.num_updates += 1

        with torch.no_grad():  # one stack and one tolist instead of six .item() calls
            stats = torch.stack([critic_loss, actor_loss, alpha_loss, alpha, -mean_log_prob, q.mean()]).tolist()
        names = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")
        return dict(zip(names, stats, strict=True))

    def state_dict(self) -> dict[str, object]:
        """Everything needed to resume exactly: networks, temperature, optimisers, noise RNG."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore what ``state_dict`` returned (possibly after a checkpoint round trip)."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        self.generator.set_state(state["generator"])
        self.num_updates = int(state["num_updates"])
