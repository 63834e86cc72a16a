"""What a policy is (docs/design.md, decision 6): one builder per policy name, as an Acme agent is.

A :class:`PolicyBuilder` gives, for one policy:

* ``spec``: the columns its transitions carry (the core columns plus what it executed), which
  are both the wire schema and the replay's columns;
* ``make_policy``: the acting policy an actor runs (observation, task and the step's constraint
  in; action, what was executed and its execution trace out);
* ``make_learner``: its learner, which says which networks it updates, with which optimisers,
  on which :class:`Schedule` (rate, minibatch size, replay columns, phase) and how to update them.

The actor and learner services are the same for every policy: they only call these.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, Protocol, Self, TypeVar, cast

import numpy as np
from torch import Tensor, nn

from modec.emulation.costs import UnitCatalog
from modec.emulation.devices import ExecutionTrace
from modec.envs import ACTION_DIM, STATE_DIM, resolve_tasks
from modec.errors import ConfigError
from modec.imitation.config import LearningPlan
from modec.learning.schedule import Schedule
from modec.policies.config import PolicyConfig
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import TransitionSpec


@dataclass(frozen=True)
class EnvSpec:
    """The sizes a policy is built for: the observation and the action.

    State observations are float32: the 39-dim state, then the task one-hot. Pixel observations
    (``image_size`` > 0) are uint8: the 3 x S x S frame, then the task one-hot. Encoded ones
    (``latent_size`` > 0, ``--encoder``) are float32: a frozen encoder's latent of the frame, then
    the task one-hot; a policy treats the latent as its state.
    """

    obs_dim: int
    action_dim: int = ACTION_DIM
    image_size: int = 0
    latent_size: int = 0

    @property
    def pixels(self) -> bool:
        return self.image_size > 0

    @property
    def obs_dtype(self) -> str:
        return "uint8" if self.pixels else "float32"

    @property
    def state_dim(self) -> int:
        """What comes before the one-hot in a non-pixel observation: the state or the latent."""
        return self.latent_size or STATE_DIM

    @property
    def n_tasks(self) -> int:
        return self.obs_dim - (3 * self.image_size**2 if self.pixels else self.state_dim)

    @classmethod
    def of_env(cls, env: Any) -> EnvSpec:
        """The spec of a :class:`modec.envs.MultiTaskEnv` (or of one seen through an encoder)."""
        latent = getattr(env, "latent_size", 0)
        image = env.image_size if env.pixels else 0
        return cls(obs_dim=env.obs_dim, action_dim=env.action_dim, image_size=image, latent_size=latent)

    @classmethod
    def of_tasks(cls, tasks: str, obs: str = "state", image_size: int = 64, latent_size: int = 0) -> EnvSpec:
        """The spec of a task-set setting (``seed10``, ``mt10``, ``a,b,c``) and observation kind;
        ``latent_size`` > 0: pixels seen through an encoder of that latent."""
        n = len(resolve_tasks(tasks))
        if latent_size > 0:
            return cls(obs_dim=latent_size + n, latent_size=latent_size)
        if obs == "pixels":
            return cls(obs_dim=3 * image_size**2 + n, image_size=image_size)
        return cls(obs_dim=STATE_DIM + n)

    @classmethod
    def of_settings(cls, settings: Any) -> EnvSpec:
        """The spec of a run's settings (``tasks``, ``obs``, ``net.image_size``, ``encoder``)."""
        latent = 0
        if getattr(settings, "encoder", None) is not None:
            from modec.encoders.frozen import check_encoder

            latent = check_encoder(settings.encoder, settings.obs, settings.net.image_size)["latent_size"]
        return cls.of_tasks(settings.tasks, settings.obs, settings.net.image_size, latent)


ExecutedColumns = Mapping[str, np.ndarray | np.generic]
"""What a policy executed, per policy column of its spec: an array (a mask) or a scalar (a width, a depth)."""


@dataclass(frozen=True)
class PolicyOutput:
    """An action, what was executed to compute it, and the executed columns of its transition."""

    action: np.ndarray  # float32 (action_dim,), in [-1, 1]
    trace: ExecutionTrace
    executed: ExecutedColumns = field(default_factory=dict)  # the spec's policy columns


class ActingPolicy(Protocol):
    """Given observation (state + task one-hot) and the step's constraint, act.

    ``network`` is the module whose parameters the learner trains and publishes; ``act`` runs only
    as much of it as the constraint allows and reports what ran. A policy never reads a device
    profile: what it knows of a device it learns from that device's latency samples.
    ``deterministic`` (evaluation): the mean action and greedy choices; ``mean_action`` (DAgger's
    collection): the mean action, while what decides how much to run still explores as in training.
    """

    name: str
    units: UnitCatalog  # what its traces count, each unit with the shape of its pixel twin

    @property
    def network(self) -> nn.Module:  # read-only here, so a policy may hold a subclass of Module
        ...

    def act(
        self, obs: np.ndarray, constraint_ms: float, deterministic: bool = False, mean_action: bool = False
    ) -> PolicyOutput: ...

    def smallest_units(self) -> Mapping[str, Mapping[str, int]]:
        """Units of the cheapest decision it can make (what no constraint below can be met with)."""


def act_batch(
    policy: ActingPolicy,
    obs: np.ndarray,
    constraints_ms: np.ndarray,
    deterministic: bool = False,
    mean_action: bool = False,
) -> list[PolicyOutput]:
    """One decision for each row of ``obs`` (B, obs_dim) under its own constraint (B,), as ``act``
    would make it for that row alone (the same choices and actions, up to float rounding; the
    exploration noise is drawn for all rows at once, so a stochastic action differs from the
    one-at-a-time draw).

    A policy may give ``act_batch(obs, constraints_ms, deterministic, mean_action)`` itself (one
    forward for every row: what lockstep evaluation runs on); otherwise its ``act`` decides row by
    row. Each output's trace reports its share of the batch's wall time."""
    own = getattr(policy, "act_batch", None)
    if own is not None:
        return cast(list[PolicyOutput], own(obs, constraints_ms, deterministic, mean_action))
    return [policy.act(o, float(c), deterministic, mean_action) for o, c in zip(obs, constraints_ms, strict=True)]


class PolicyLearner(Protocol):
    """A policy's learning side: the networks it owns, their optimisers and schedules.

    Every learner subclasses :class:`modec.learning.scheduled.ScheduledLearner`, which gives the
    counts, the dispatch and every hook below a default; the service decides when to publish the
    acting network and when to checkpoint (``--sac.weights-every``, ``--sac.checkpoint-every``).
    """

    schedules: tuple[Schedule, ...]

    @property
    def network(self) -> nn.Module:  # the acting network, published to the actors (read-only here: any Module)
        ...

    @property
    def updates(self) -> int:
        """Updates done over all schedules, across resumes."""
        ...

    def done(self, schedule: str) -> int:
        """Updates done by one schedule, across resumes."""
        ...

    def update(self, schedule: Schedule, minibatch: dict[str, Tensor]) -> dict[str, float]:
        """One update of ``schedule``'s networks; returns its figures for telemetry."""
        ...

    def maintain(
        self, replay: Any, received_by_device: Mapping[str, int], background: bool = False
    ) -> dict[str, float]:
        """Upkeep between updates (fitting each device's latency table, ...); the figures of what
        changed the acting network, so the service publishes it. ``background``: a slow fit runs
        beside the caller and a later call applies it. Default: nothing to do."""
        return {}

    def fitting(self) -> dict[str, Any] | None:
        """The fit running in the background (device, share done, seconds), or None."""
        return None

    def finish_fit(self, limit_s: float | None = None) -> dict[str, float]:
        """Run the background fit under way to its end (for at most ``limit_s``) and apply it,
        before the last checkpoint; the figures of what changed the acting network. Default:
        nothing to finish."""
        return {}

    def phase(self, received: int) -> str:
        """What is being learned now, for the progress line."""
        return "train"

    def normalise_observations(self, state_dim: int) -> None:
        """Learn on observations whose first ``state_dim`` entries are normalised (``--obs-norm``)."""
        ...

    def observe(self, rows: Mapping[str, Any]) -> None:
        """Rows that arrived, before any is sampled (running statistics of the observations). Default: nothing."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def describe(self) -> dict[str, Any]:
        """The effective hyper-parameters (JSON-able): ``summary.json`` shows them."""
        return {}


C = TypeVar("C", bound=PolicyConfig | None)


class PolicyBuilder(Generic[C]):
    """Everything one policy is, behind its name (an Acme agent's builder).

    A policy is one folder: a subclass of this class that sets ``name``, ``config_class`` (its
    own settings model, a :class:`~modec.policies.config.PolicyConfig` with named presets, or None
    when it has none) and ``figures``, implements :meth:`spec`, :meth:`make_policy` and
    :meth:`make_learner`, and registers an instance (:func:`modec.policies.register`). The
    settings ``--<name>.*`` and ``--<name>-preset`` are built from the registry, and the services
    call nothing but these methods. The hooks with defaults: :meth:`configure`, :meth:`identity`.

    The builder is generic over its config type (``PolicyBuilder[DSNetConfig]``; ``PolicyBuilder[None]``
    for a policy without settings), so ``self.config`` is that type; ``config_class`` is its class.
    """

    name: ClassVar[str] = ""
    config_class: ClassVar[type[PolicyConfig] | None] = None
    figures: ClassVar[Mapping[str, Mapping[str, tuple[str, str]]]] = {}  # schedule -> figure -> (plot, unit)

    def __init__(self, config: C | None = None, learning: LearningPlan | None = None, obs_norm: bool = False) -> None:
        if config is None:
            config = self._default_config()
        self.config: C = config  # this policy's own settings (None: it has none)
        self.learning = learning or LearningPlan()  # --learning and --imitation.*: what its learner does
        self.obs_norm = obs_norm  # --obs-norm: the state part normalised by running statistics

    @classmethod
    def _default_config(cls) -> C:
        """``config_class``'s default preset; None for a policy without settings of its own."""
        default = None if cls.config_class is None else cls.config_class.preset(cls.config_class.DEFAULT_PRESET)
        return cast(C, default)  # config_class is C's class (a ClassVar cannot name C), None when C is None

    def configure(self, settings: Any) -> Self:
        """This builder bound to a run's settings: the policy's own (``settings.<name>``) and how the
        run learns (``settings.learning``, ``settings.imitation``)."""
        config_class = self.config_class
        own = getattr(settings, self.name, None) if config_class is not None else None
        if own is not None and config_class is not None and not isinstance(own, config_class):
            raise ConfigError(f"{self.name}: settings of type {type(own).__name__}, need {config_class.__name__}")
        obs_norm = bool(getattr(settings, "obs_norm", False))
        config = cast(C, own) if own is not None else self.config  # own is a config_class, i.e. a C
        return type(self)(config, LearningPlan.of(settings), obs_norm)

    def build_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> ActingPolicy:
        """What the services run: :meth:`make_policy`, seeing its observations through the
        published ``obs_norm`` when the run normalises them."""
        policy = self.make_policy(env, net, device, seed)
        if not self.obs_norm:
            return policy
        from modec.learning.normalizer import ObsNormalizer
        from modec.policies.normalized import NormalizedPolicy

        return NormalizedPolicy(policy, ObsNormalizer(_normalised_dim(env)))

    def build_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> PolicyLearner:
        """What the learner service runs: :meth:`make_learner`, with the running statistics of the
        observations when the run normalises them (their ``obs_norm`` joins the acting network)."""
        learner = self.make_learner(env, net, sac, seed)
        if self.obs_norm:
            learner.normalise_observations(_normalised_dim(env))
        return learner

    def identity(self) -> dict[str, Any]:
        """What of its own settings shapes its networks (a checkpoint must agree on it). Default: nothing."""
        return {}

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        """The transition columns (wire and replay) of this policy."""
        raise NotImplementedError

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> ActingPolicy:
        """The acting policy an actor runs on ``device`` (a name: the policy never reads its profile)."""
        raise NotImplementedError

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> PolicyLearner:
        """The learner; it builds its own copy of the acting network."""
        raise NotImplementedError


def _normalised_dim(env: EnvSpec) -> int:
    if env.pixels:
        raise ConfigError("obs_norm normalises a state or an encoder's latent: drop --obs-norm with --obs pixels")
    return env.state_dim
