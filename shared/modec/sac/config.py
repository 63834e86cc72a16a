"""SAC hyper-parameters: one frozen model and its named presets (docs/design.md, decision 7)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from modec.errors import ConfigError


class SACConfig(BaseModel):
    """Hyper-parameters of the SAC learner. Out-of-range values raise ConfigError.

    The field defaults are the ``small`` preset, the default one: a preset is a starting point
    that single settings (``--sac.batch-size 64``) override.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    gamma: float = Field(0.99, description="discount factor, in (0, 1)")
    tau: float = Field(0.005, description="soft target update rate, in (0, 1]")
    actor_lr: float = Field(3e-4, description="Adam learning rate of the actor")
    critic_lr: float = Field(3e-4, description="Adam learning rate of the twin critic")
    alpha_lr: float = Field(3e-4, description="Adam learning rate of the entropy temperature")
    init_alpha: float = Field(1.0, description="initial entropy temperature alpha (> 0)")
    target_entropy: float | None = Field(
        None, description="entropy the temperature steers towards; null means -action_dim"
    )
    batch_size: int = Field(128, description="transitions per gradient update (the minibatch)")
    buffer_size: int = Field(100_000, description="replay buffer capacity in transitions")
    learning_starts: int = Field(1_000, description="env steps in the buffer before updates start")
    replay_ratio: float = Field(0.25, description="gradient updates per collected env step (> 0; 1/12 in the seed)")
    critic_hidden: tuple[int, ...] = Field((256, 256), description="hidden widths of each critic")
    critic_layernorm: bool = Field(False, description="LayerNorm after each hidden layer of the (state) critics")
    alpha_per_task: bool = Field(
        False, description="one entropy temperature per task (MT-SAC), each towards the target entropy"
    )
    # ~2 versions/s at this CPU's update rate; each is ~1.7 MB
    weights_every: int = Field(25, description="publish actor weights every K updates")
    checkpoint_every: int = Field(5_000, description="write a checkpoint every K updates; 0 = only at the end")

    @model_validator(mode="after")
    def _check(self) -> SACConfig:
        # ConfigError is not a ValueError, so pydantic lets it through unwrapped.
        def fail(name: str, rule: str) -> None:
            raise ConfigError(f"sac.{name} = {getattr(self, name)!r}: must be {rule}")

        if not 0.0 < self.gamma < 1.0:
            fail("gamma", "in (0, 1), e.g. 0.99")
        if not 0.0 < self.tau <= 1.0:
            fail("tau", "in (0, 1], e.g. 0.005")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha", "replay_ratio"):
            if not getattr(self, name) > 0.0:
                fail(name, "> 0")
        if self.batch_size < 1:
            fail("batch_size", ">= 1")
        if self.buffer_size < self.batch_size:
            fail("buffer_size", f">= batch_size ({self.batch_size})")
        if self.learning_starts < 0:
            fail("learning_starts", ">= 0")
        if self.learning_starts > self.buffer_size:
            fail("learning_starts", f"<= buffer_size ({self.buffer_size})")
        if not self.critic_hidden or any(width < 1 for width in self.critic_hidden):
            fail("critic_hidden", "a non-empty tuple of positive widths, e.g. (256, 256)")
        if self.weights_every < 1:
            fail("weights_every", ">= 1")
        if self.checkpoint_every < 0:
            fail("checkpoint_every", ">= 0 (0 = only at the end)")
        return self

    def entropy_target(self, action_dim: int) -> float:
        """The entropy the temperature is tuned towards: ``target_entropy`` or ``-action_dim``."""
        return -float(action_dim) if self.target_entropy is None else self.target_entropy

    def replace(self, **changes: object) -> SACConfig:
        """A copy with ``changes`` applied and validated (``model_copy`` would not validate)."""
        return SACConfig(**{**self.model_dump(), **changes})

    @classmethod
    def preset(cls, name: str) -> SACConfig:
        """The named preset; ConfigError lists the names if ``name`` is not one of them."""
        if name not in PRESETS:
            raise ConfigError(f"unknown SAC preset {name!r}; choose one of {sorted(PRESETS)}")
        return PRESETS[name]


PRESETS: dict[str, SACConfig] = {
    # The seed paper: lr 1e-4, batch 60, "train frequency 12, one gradient step" = 1/12.
    "paper": SACConfig(
        actor_lr=1e-4,
        critic_lr=1e-4,
        alpha_lr=1e-4,
        batch_size=60,
        learning_starts=5_000,
        replay_ratio=1 / 12,
        weights_every=100,
        checkpoint_every=10_000,
    ),
    # Sized for a 2-core CPU: one update costs several actor steps, so update less than once a step.
    "small": SACConfig(),
    # For tests: everything small and frequent.
    "tiny": SACConfig(
        actor_lr=1e-3,
        critic_lr=1e-3,
        alpha_lr=1e-3,
        batch_size=32,
        buffer_size=5_000,
        learning_starts=64,
        replay_ratio=0.5,
        critic_hidden=(64, 64),
        weights_every=10,
        checkpoint_every=0,
    ),
}

DEFAULT_PRESET = "small"
