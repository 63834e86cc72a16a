"""SAC as a policy's learner: one schedule that trains actor, twin critic and temperature.

The learner of every policy whose acting network maps ``obs`` to ``(mean, log_std)`` and is
trained end to end by SAC (``static`` today). Policies with more parts (a selector, an adapter)
compose their own learners from :class:`modec.sac.learning.SAC` and further schedules.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn

from modec.learning.schedule import Schedule
from modec.policies.base import EnvSpec
from modec.sac.config import SACConfig
from modec.sac.learning import SAC, SAC_COLUMNS

SAC_FIGURES: dict[str, tuple[str, str]] = {
    # figure -> (plot, unit): one unit per dashboard plot
    "critic_loss": ("critic loss", "TD error^2"),
    "q_mean": ("Q", "return"),
    "actor_loss": ("actor loss", "alpha*log pi - Q"),
    "entropy": ("entropy", "nats"),
    "alpha": ("temperature", "alpha"),
    "alpha_loss": ("temperature loss", "-alpha*[log pi + target]"),
}
"""What a SAC schedule reports per update, for telemetry and the dashboard."""


def make_critic(env: EnvSpec, config: SACConfig) -> nn.Module | None:
    """The twin critic for ``env``: None (SAC's MLPs) on the state, conv trunks on pixels."""
    if not env.pixels:
        return None
    from modec.policies.pixels import PixelTwinCritic

    return PixelTwinCritic(env.n_tasks, env.image_size, env.action_dim, config.critic_hidden)


class SACLearner:
    """Plain SAC on the core columns, at ``config.replay_ratio`` updates per env step."""

    def __init__(self, network: nn.Module, env: EnvSpec, config: SACConfig, seed: int) -> None:
        self.network = network
        self.config = config
        self.sac = SAC(network, env.obs_dim, env.action_dim, config, seed=seed, critic=make_critic(env, config))
        self.schedules = (
            Schedule(
                name="sac",
                ratio=config.replay_ratio,
                batch_size=config.batch_size,
                learning_starts=config.learning_starts,
                columns=SAC_COLUMNS,
                networks=("actor", "critic", "log_alpha"),
            ),
        )
        self.weights_every = config.weights_every
        self.checkpoint_every = config.checkpoint_every

    @property
    def updates(self) -> int:
        return self.sac.num_updates

    def done(self, schedule: str) -> int:
        return self.sac.num_updates

    def update(self, schedule: Schedule, minibatch: dict[str, Tensor]) -> dict[str, float]:
        return self.sac.update(minibatch)

    def state_dict(self) -> dict[str, Any]:
        return {"sac": self.sac.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sac.load_state_dict(state["sac"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.config.model_dump(mode="json"),
            "schedules": {s.name: s.describe() for s in self.schedules},
            # one fused Adam, a parameter group each (one backward and one step per update)
            "optimisers": {
                "actor": f"Adam(lr={self.config.actor_lr}, fused, one step with critic and log_alpha)",
                "critic": f"Adam(lr={self.config.critic_lr}, fused, one step with actor and log_alpha)",
                "log_alpha": f"Adam(lr={self.config.alpha_lr}, fused, one step with actor and critic)",
            },
        }
