"""SAC as a policy's learner: what every policy whose acting network is trained by SAC shares.

:class:`SACLearner` is the learner of a policy whose acting network maps ``obs`` to
``(mean, log_std)`` and is trained end to end by SAC (``static``); policies with more parts (a
selector, an adapter) build on :class:`~modec.learning.scheduled.ScheduledLearner` with a
:func:`~modec.learning.schedule.sac_schedule` beside their own schedules. :func:`make_critic` is
the twin critic every one of them uses, :data:`SAC_FIGURES` what a SAC update reports.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from modec.learning.schedule import sac_schedule
from modec.learning.scheduled import ScheduledLearner
from modec.policies.base import EnvSpec
from modec.sac.config import SACConfig
from modec.sac.learning import SAC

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


def sac_optimisers(config: SACConfig) -> dict[str, str]:
    """How SAC's update steps its parameters: one fused Adam, a parameter group each (one backward, one step)."""
    return {
        "actor": f"Adam(lr={config.actor_lr}, fused, one step with critic and log_alpha)",
        "critic": f"Adam(lr={config.critic_lr}, fused, one step with actor and log_alpha)",
        "log_alpha": f"Adam(lr={config.alpha_lr}, fused, one step with actor and critic)",
    }


class SACLearner(ScheduledLearner[nn.Module]):
    """Plain SAC on the core columns, at ``config.replay_ratio`` updates per env step."""

    def __init__(self, network: nn.Module, env: EnvSpec, config: SACConfig, seed: int) -> None:
        self.config = config
        self.sac = SAC(network, env.obs_dim, env.action_dim, config, seed=seed, critic=make_critic(env, config))
        super().__init__(network, [(sac_schedule("sac", config), self.sac.update)])

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "sac": self.sac.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.config.model_dump(mode="json"),
            **super().describe(),
            "optimisers": sac_optimisers(self.config),
        }
