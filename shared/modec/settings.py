"""Settings, each declared once, in groups that the commands compose.

* :class:`RunSettings` (every process): run identity, output folder, seed, logging, Rerun;
  :class:`ServiceSettings` adds the Zenoh session of a service process.
* Mixins shared by several commands, declared here once: :class:`ExperimentSettings` (policy,
  tasks, network: actor, learner and ``up``), :class:`TrainingSettings` (the SAC preset and its
  hyper-parameters: learner and ``up``), :class:`ConstraintSettings` (budget specs: budget service
  and ``up``), :class:`FleetModeSettings` (realtime, flow control: actor and ``up``),
  :class:`RunLengthSettings` (steps per actor).
* Service-only tunables live beside their service (``services/<name>/settings.py``); ``modec up``
  nests them under the service's name (``--learner.credit-chunk``).

Models never read the environment by themselves: :mod:`modec.sources` loads a command's settings
from the command line, the environment and ``--config``, in that order of precedence.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Protocol

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, create_model, field_validator, model_validator
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from modec.errors import ConfigError
from modec.imitation.config import ImitationConfig, Learning
from modec.policies import available, builders
from modec.sac.config import DEFAULT_PRESET, PRESETS, SACConfig
from modec.topology import ModularNetConfig
from modec.wire.keys import check_chunk
from modec.wire.security import SecureProfile, read_acl, read_secret
from modec.wire.transport import Mode


def check_tasks(value: str) -> str:
    """A task-set setting that names real tasks (ConfigError listing the choices otherwise)."""
    from modec.envs import resolve_tasks

    resolve_tasks(value)
    return value


def check_policy(value: str) -> str:
    from modec.policies import get_builder

    get_builder(value)
    return value


def check_sac_preset(value: str) -> str:
    SACConfig.preset(value)
    return value


def check_device(value: str) -> str:
    from modec.emulation.devices import get_profile

    get_profile(value)
    return value


def check_budget_spec(value: str) -> str:
    from modec.emulation.budget import parse_spec

    parse_spec(value)
    return value


# Setting types that check their value when the settings are built (fail fast, say what to change).
TaskSet = Annotated[str, AfterValidator(check_tasks)]
PolicyName = Annotated[str, AfterValidator(check_policy)]
SacPreset = Annotated[str, AfterValidator(check_sac_preset)]
DeviceName = Annotated[str, AfterValidator(check_device)]
BudgetSpec = Annotated[str, AfterValidator(check_budget_spec)]
Resample = Literal["step", "episode"]


def configurable_policies() -> list[Any]:
    """The registered builders with settings of their own (a ``config_class``), in registration order."""
    return [b for b in builders() if b.config_class is not None]


DEVICE_CHOICES = "nano, xavier, orin, host"


class _Presets(Protocol):
    """A settings model with named presets (a policy's config, SACConfig, EncoderConfig)."""

    @classmethod
    def preset(cls, name: str) -> BaseModel: ...


def _lay_over_preset(data: Any, group: str, setting: str, model: type[_Presets], default: str) -> Any:
    """``data[group]`` given as a (partial) mapping is laid over the preset ``data[setting]`` names."""
    if not isinstance(data, dict) or isinstance(data.get(group), model):
        return data
    preset = model.preset(str(data.get(setting, default)))
    overrides = data.get(group) or {}
    if not isinstance(overrides, dict):
        return data  # let validation name the problem
    return {**data, group: {**preset.model_dump(), **overrides}}


class ZenohSettings(BaseModel):
    """How this process joins the Zenoh network."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode = Field(default="peer", description="peer (embedded default), client (to a router) or router")
    listen: list[str] = Field(default=[], description="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    connect: list[str] = Field(default=[], description="endpoints to connect to")
    # the secure profile (docs/security.md): mutual TLS, user and password, the router's ACL
    tls_root_ca: Path | None = Field(default=None, description="PEM certificate of the run's CA (tls/ endpoints)")
    tls_cert: Path | None = Field(default=None, description="PEM certificate of this process, signed by the CA")
    tls_key: Path | None = Field(default=None, description="PEM private key of tls_cert")
    user: str | None = Field(default=None, description="Zenoh user name (the identity: learner, actor.<id>, ...)")
    password_file: Path | None = Field(
        default=None, description="file holding the user's password (read when connecting, never recorded)"
    )
    users_file: Path | None = Field(default=None, description="router: the user:password dictionary file")
    acl_file: Path | None = Field(
        default=None, description="router: JSON access-control block (python -m modec.wire.security acl ...)"
    )

    @model_validator(mode="after")
    def _secure_profile_complete(self) -> ZenohSettings:
        files = ("tls_root_ca", "tls_cert", "tls_key", "password_file", "users_file", "acl_file")
        for name in files:
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ConfigError(f"zenoh.{name} = {str(path)!r}: no such file; give the path of an existing file")
        tls_files = {n: getattr(self, n) for n in ("tls_root_ca", "tls_cert", "tls_key")}
        tls_endpoints = [e for e in [*self.listen, *self.connect] if e.startswith("tls/")]
        if (tls_endpoints or any(tls_files.values())) and not all(tls_files.values()):
            missing = ", ".join(f"zenoh.{n}" for n, v in tls_files.items() if v is None)
            why = f"the endpoint {tls_endpoints[0]}" if tls_endpoints else "mutual TLS"
            raise ConfigError(f"{missing} not set: {why} needs zenoh.tls_root_ca, zenoh.tls_cert and zenoh.tls_key")
        if any(tls_files.values()) and not tls_endpoints:
            raise ConfigError(
                f"zenoh.tls_cert = {str(self.tls_cert)!r} but no endpoint is tls/: use tls/HOST:PORT endpoints "
                "(TLS certificates on tcp/ links would give a silently unencrypted run)"
            )
        if (self.user is None) != (self.password_file is None):
            raise ConfigError("zenoh.user and zenoh.password_file go together: set both, or neither")
        for name in ("users_file", "acl_file"):
            if getattr(self, name) is not None and self.mode != "router":
                raise ConfigError(f"zenoh.{name} is the router's: set zenoh.mode = router, or drop it")
        return self

    def secure_profile(self) -> SecureProfile | None:
        """This process's part of the secure profile (the password read now), or None if it has none."""
        if not any(getattr(self, n) is not None for n in ("tls_root_ca", "user", "users_file", "acl_file")):
            return None
        return SecureProfile(
            root_ca=self.tls_root_ca,
            cert=self.tls_cert,
            key=self.tls_key,
            user=self.user,
            password=read_secret(self.password_file, "zenoh.password_file") if self.password_file else None,
            users_file=self.users_file,
            access_control=read_acl(self.acl_file) if self.acl_file else None,
        )


class CommandSettings(BaseSettings):
    """Base of every command's settings: frozen, unknown keys refused, no hidden sources."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__", frozen=True)

    config: Path | None = Field(
        default=None, description="TOML file of settings, same keys as the options (the command line wins)"
    )

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        # modec.sources.load reads the command line, the environment and --config; a model built
        # in code takes only what it is given
        return (init_settings,)


class RunSettings(CommandSettings):
    """Identity and outputs of the run a process belongs to."""

    run_id: str = Field(default="default", description="run id: Zenoh key prefix and Rerun recording id")
    policy: PolicyName = Field(default="static", description=f"policy the run trains: {', '.join(available())}")
    run_actors: list[str] = Field(
        default=[],
        description="actor ids of the whole run, for the dashboard's tabs; empty means this process's own",
    )
    run_learning: Learning | None = Field(
        default=None,
        description="the run's learning mode, for the dashboard's plots; none means this process's own (or sac)",
    )
    out: Path | None = Field(default=None, description="run folder; none means runs/<run_id>")
    seed: int = Field(default=0, ge=0, description="master seed")
    rerun_url: str | None = Field(
        default=None,
        description="stream to a Rerun viewer (rerun+http://host:9876/proxy) instead of .rrd files",
    )
    rerun: bool = Field(default=True, description="log to Rerun at all")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, value: str) -> str:
        return check_chunk(value, "run_id")

    @property
    def folder(self) -> Path:
        return self.out if self.out is not None else Path("runs") / self.run_id


class ServiceSettings(RunSettings):
    """A service's run identity plus how it joins the Zenoh network (each service extends it)."""

    zenoh: ZenohSettings = Field(default_factory=ZenohSettings, description="Zenoh session")
    restart: int = Field(
        default=0, ge=0, description="times this process was restarted (modec up sets it; it names the process's files)"
    )


class _ExperimentBase(BaseModel):
    """What is trained on what: the same in the actors and the learner (the policy is the run's).

    Every registered policy with settings of its own adds two fields (built from the registry
    below): ``<name>_preset`` (``--<name>-preset``) and ``<name>`` (``--<name>.*``), the preset
    laid under whatever of it is given.
    """

    PRESET_GROUPS: ClassVar[dict[str, str]] = {b.name: f"{b.name}_preset" for b in configurable_policies()}

    tasks: TaskSet = Field(default="seed10", description="task set: seed10, mt10, mt50 or a comma list of tasks")
    obs: Literal["state", "pixels"] = Field(
        default="state", description="observation: the 39-d state, or the corner camera at --net.image-size px"
    )
    obs_norm: bool = Field(
        default=False,
        description=(
            "normalise the state part of observations by running mean and std (the statistics travel with "
            "the published weights)"
        ),
    )
    net: ModularNetConfig = Field(default_factory=ModularNetConfig, description="policy network sizes")
    encoder: Path | None = Field(
        default=None,
        description=(
            "checkpoint of modec encoders train: with --obs pixels the actors run it frozen on their frames "
            "(charged as the encoder latency) and the policy learns from its latent"
        ),
    )

    @model_validator(mode="before")
    @classmethod
    def _policy_presets_under_overrides(cls, data: Any) -> Any:
        for builder in configurable_policies():
            model = builder.config_class
            data = _lay_over_preset(data, builder.name, f"{builder.name}_preset", model, model.DEFAULT_PRESET)
        return data

    @model_validator(mode="after")
    def _encoder_fits(self) -> Any:
        if self.encoder is not None:
            from modec.encoders.frozen import check_encoder

            check_encoder(self.encoder, self.obs, self.net.image_size)
        return self

    def policy_settings(self) -> dict[str, Any]:
        """Every policy's preset and settings, as these settings hold them (to pass on whole)."""
        return {key: getattr(self, key) for b in configurable_policies() for key in (f"{b.name}_preset", b.name)}


def _policy_fields() -> dict[str, Any]:
    """``<name>_preset`` and ``<name>`` for every registered policy that has settings of its own."""
    fields: dict[str, Any] = {}
    for builder in configurable_policies():
        model, name = builder.config_class, builder.name
        presets = ", ".join(model.PRESETS)
        fields[f"{name}_preset"] = (
            str,
            Field(
                default=model.DEFAULT_PRESET,
                description=f"{name} policy preset, the starting point of --{name}.*: {presets}",
            ),
        )
        fields[name] = (
            model,
            Field(
                default_factory=lambda model=model: model.preset(model.DEFAULT_PRESET),
                description=f"the {name} policy's own settings (defaults: the preset's)",
            ),
        )
    return fields


if TYPE_CHECKING:
    ExperimentSettings = _ExperimentBase
else:
    ExperimentSettings = create_model(
        "ExperimentSettings", __base__=_ExperimentBase, __module__=__name__, **_policy_fields()
    )
    ExperimentSettings.__doc__ = _ExperimentBase.__doc__


class TrainingSettings(BaseModel):
    """How the learner trains: a SAC preset, and any of its hyper-parameters overridden."""

    PRESET_GROUPS: ClassVar[dict[str, str]] = {"sac": "sac_preset"}

    sac_preset: SacPreset = Field(
        default=DEFAULT_PRESET,
        description=f"SAC preset, the starting point of every --sac.* setting: {', '.join(PRESETS)}",
    )
    sac: SACConfig = Field(default_factory=SACConfig, description="SAC hyper-parameters (defaults: the preset's)")

    @model_validator(mode="before")
    @classmethod
    def _preset_under_overrides(cls, data: Any) -> Any:
        return _lay_over_preset(data, "sac", "sac_preset", SACConfig, DEFAULT_PRESET)


class LearningModeSettings(BaseModel):
    """How the run learns: SAC alone, SAC with behaviour cloning, or DAgger (:mod:`modec.imitation.config`).

    The actors read it too: they label every transition with the expert's action, and under
    ``dagger`` execute it on a decaying share of their steps and act with the mean action."""

    learning: Learning = Field(
        default="sac", description="sac (the seed's protocol), sac-bc (SAC + behaviour cloning) or dagger"
    )
    imitation: ImitationConfig = Field(
        default_factory=ImitationConfig, description="learning from the expert: BC weight, DAgger beta, regression"
    )
    cut_after_success: int | None = Field(
        default=None,
        ge=0,
        description=(
            "cut a training episode (truncated: values bootstrap) this many steps after its first success, "
            "to collect more goals per step; none: every episode runs --actor.max-episode-steps"
        ),
    )


class ConstraintSettings(BaseModel):
    """The inference-time constraints each actor gets (docs/design.md, decision 5)."""

    budget_presets: dict[str, BudgetSpec] = Field(
        default={},
        description=(
            "budget spec per device or actor id: a Table A.13 preset, normal:MEAN:STD[:LOW:HIGH] (clipped to "
            "LOW..HIGH, else to MEAN +/- 2 STD), fixed:MS, uniform:LOW:HIGH or trace:PATH, in ms or with x "
            'for fractions of the full latency; e.g. {"orin": "normal:9:3", "xavier": "fixed:16"}'
        ),
    )
    resample: Resample = Field(default="step", description="draw a new constraint every step or every episode")
    resample_by: dict[str, Resample] = Field(
        default={}, description='resampling per device or actor id, e.g. {"nano": "episode"}'
    )


class FleetModeSettings(BaseModel):
    """How actors pace themselves."""

    realtime: bool = Field(
        default=False, description="pace actors to their emulated clock (one control period = the constraint)"
    )
    flow_control: bool = Field(default=True, description="actors wait for the learner's credits (replay ratio)")
    task_split: Literal["all", "partition"] = Field(
        default="all",
        description="all: every actor runs every task (from its own start); partition: each task on one actor",
    )
    offline_steps: int = Field(
        default=2000,
        ge=0,
        description="env steps an actor may take beyond its last grant while the learner is down (kept to resend)",
    )


class RunLengthSettings(BaseModel):
    steps: int = Field(default=20000, ge=1, description="environment steps per actor, then stop")


class TrainingEvalSettings(BaseModel):
    """Evaluation during training, as SB3's EvalCallback: the learner's current weights, every
    ``every`` env steps, deterministic episodes on goals no training actor sees (``goals`` per task,
    drawn by the run's seed, the same at every evaluation; an episode stops at its first success);
    the best weights are kept beside the last checkpoint (``learner/best/``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    every: int = Field(default=10_000, ge=0, description="env steps (all actors) between evaluations; 0 = none")
    goals: int = Field(
        default=3,
        ge=1,
        le=50,
        description="goals per task in each evaluation (goals x tasks episodes), the same goals every time",
    )
    episodes: int | None = Field(
        default=None,
        ge=1,
        description=(
            "episodes per evaluation instead: the first N of the goals x tasks episodes (each task's first "
            "goal, then each one's second, ...); none: all of them"
        ),
    )
    device: DeviceName = Field(default="orin", description="the device the evaluator emulates")
    constraint: BudgetSpec = Field(default="orin-12-2", description="the evaluator's budget spec")


class TrainingEvalGroup(BaseModel):
    eval: TrainingEvalSettings = Field(default_factory=TrainingEvalSettings, description="evaluation during training")
