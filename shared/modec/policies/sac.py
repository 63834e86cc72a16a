"""SAC as a policy's learner: what every policy whose acting network is trained by SAC shares.

:class:`SACLearner` is the learner of a policy whose acting network maps ``obs`` to
``(mean, log_std)`` and is trained end to end by SAC (``static``); policies with more parts (a
selector, an adapter) build on :class:`~modec.learning.scheduled.ScheduledLearner` with a
:func:`~modec.learning.schedule.sac_schedule` beside their own schedules. :func:`make_critic` is
the twin critic every one of them uses, :data:`SAC_FIGURES` what a SAC update reports.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from torch import Tensor, nn

from modec.imitation.config import LearningPlan
from modec.imitation.losses import Regression
from modec.learning.schedule import Schedule, sac_schedule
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
    "bc_loss": ("behaviour cloning loss", "squared distance to the expert's action"),
    "bc_weight": ("behaviour cloning weight", "times 1 + mean |Q|"),
    "lr": ("regression learning rate", "Adam lr"),
}
"""What a SAC schedule reports per update, for telemetry and the dashboard."""

REPORTED: dict[str, frozenset[str]] = {
    "sac": frozenset(SAC_FIGURES) - {"bc_loss", "bc_weight", "lr"},
    "sac-bc": frozenset(SAC_FIGURES) - {"lr"},  # bc_loss while the BC weight is above 0
    "dagger": frozenset({"bc_loss", "lr"}),  # the regression alone: no critic, no temperature
}
"""Which of :data:`SAC_FIGURES` an acting schedule reports in each learning mode."""


def learning_figures(
    figures: Mapping[str, Mapping[str, tuple[str, str]]], learning: str
) -> dict[str, dict[str, tuple[str, str]]]:
    """``figures`` (schedule -> figure -> (plot, unit)) less SAC's that ``learning`` never reports,
    so the dashboard has no plot that stays empty."""
    dropped = frozenset(SAC_FIGURES) - REPORTED[learning]
    return {schedule: {k: v for k, v in plots.items() if k not in dropped} for schedule, plots in figures.items()}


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


Minibatch = dict[str, Tensor]


def acting_schedule(
    name: str, sac: SACConfig, learning: LearningPlan, extra_columns: Sequence[str] = (), networks: Sequence[str] = ()
) -> Schedule:
    """The schedule that trains the acting network in the run's learning mode: SAC's (``sac``, and
    ``sac-bc`` with the expert's action too), or DAgger's regression on the expert's labels
    (``--imitation.ratio``, ``batch-size``, ``learning-starts``; no critic)."""
    networks = tuple(networks) or ("actor", "critic", "log_alpha")
    if learning.dagger:
        im = learning.imitation
        return Schedule(
            name, im.ratio, im.batch_size, im.learning_starts, ("obs", "expert_action", *extra_columns), networks[:1]
        )
    return sac_schedule(name, sac, (*extra_columns, *(("expert_action",) if learning.bc else ())), networks)


class ActingUpdate:
    """One update of an acting network ``sac.actor(obs, *condition) -> (mean, log_std)`` in the
    run's learning mode: SAC, SAC with the BC term at its decayed weight, or DAgger's regression.

    ``transform`` rewrites a minibatch first (e.g. rows trained at other widths or masks);
    ``means`` gives the pre-tanh means to regress under DAgger (default: the actor under each
    row's own condition; RL-AA gives every depth's). ``done()`` is the updates this schedule has
    done, so the BC weight follows the env steps they stand for (updates / ratio)."""

    def __init__(
        self,
        sac: SAC,
        learning: LearningPlan,
        schedule: Schedule,
        done: Callable[[], int],
        transform: Callable[[Minibatch], Minibatch] | None = None,
        means: Callable[[Minibatch], Tensor] | None = None,
    ) -> None:
        self.sac, self.learning, self.schedule, self.done = sac, learning, schedule, done
        self.transform = transform or (lambda minibatch: minibatch)
        self.means = means or self._own_means
        self.regression = (
            Regression(sac.actor.parameters(), learning.imitation.lr, learning.imitation.loss)
            if learning.dagger
            else None
        )

    def _own_means(self, minibatch: Minibatch) -> Tensor:
        condition = () if self.sac.condition is None else (minibatch[self.sac.condition],)
        return self.sac.actor(minibatch["obs"], *condition)[0]

    def __call__(self, minibatch: Minibatch) -> dict[str, float]:
        minibatch = self.transform(minibatch)
        if self.regression is not None:
            lr = self.learning.imitation.lr_at(self.done() / self.schedule.ratio)
            return {**self.regression.update(minibatch, self.means, lr), "lr": lr}
        weight = self.learning.sac_bc_weight(self.done() / self.schedule.ratio)
        figures = self.sac.update(minibatch, bc_weight=weight)
        if self.learning.bc:
            figures["bc_weight"] = weight
        return figures

    def state_dict(self) -> dict[str, Any]:
        return {} if self.regression is None else {"regression": self.regression.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.regression is not None:
            self.regression.load_state_dict(state["regression"])


class SACLearner(ScheduledLearner[nn.Module]):
    """The acting network alone, by SAC (``sac``, ``sac-bc``) or DAgger's regression, at the
    schedule's rate (``--sac.replay-ratio``, or ``--imitation.ratio`` under DAgger)."""

    def __init__(
        self, network: nn.Module, env: EnvSpec, config: SACConfig, seed: int, learning: LearningPlan | None = None
    ) -> None:
        self.config, self.learning = config, learning or LearningPlan()
        self.sac = SAC(
            network,
            env.obs_dim,
            env.action_dim,
            config,
            seed=seed,
            critic=make_critic(env, config),
            n_tasks=env.n_tasks,
        )
        schedule = acting_schedule("sac", config, self.learning)
        self.acting = ActingUpdate(self.sac, self.learning, schedule, lambda: self.done("sac"))
        super().__init__(network, [(schedule, self.acting)])

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "sac": self.sac.state_dict(), "acting": self.acting.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])
        self.acting.load_state_dict(state["acting"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.config.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "optimisers": sac_optimisers(self.config),
        }


def describe_learning(learning: LearningPlan) -> dict[str, Any]:
    """The run's learning mode and, beside SAC, its imitation settings (``summary.json``)."""
    return {
        "learning": learning.mode,
        **({"imitation": learning.imitation.model_dump()} if learning.mode != "sac" else {}),
    }
