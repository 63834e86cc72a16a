"""Settings of one actor (env prefix MODEC_ACTOR_)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.settings import (
    DEVICE_CHOICES,
    DeviceName,
    ExperimentSettings,
    FleetModeSettings,
    LearningModeSettings,
    RunLengthSettings,
    ServiceSettings,
)
from modec.wire.keys import check_chunk


class ActorTuning(BaseModel):
    """Settings only an actor reads (``modec up --actor.<name>``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_episode_steps: int = Field(default=500, ge=1, description="episode length (Meta-World: 500)")
    transition_batch: int = Field(default=64, ge=1, description="transitions per message")
    transition_max_delay_ms: float = Field(default=50.0, gt=0, description="longest a transition waits to be sent")
    default_constraint_ms: float | None = Field(
        default=None,
        gt=0,
        description="constraint used until the budget service answers; none means the device's full latency",
    )
    weights_timeout_s: float = Field(default=120.0, gt=0, description="how long to wait for the first weights")
    stats_every_s: float = Field(default=1.0, gt=0, description="how often to publish stats and flush metrics")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads in this process")
    learner_timeout_s: float = Field(
        default=5.0, gt=0, description="silence after which the learner counts as down (then --offline-steps apply)"
    )
    resend_after_s: float = Field(
        default=5.0, gt=0, description="resend unacknowledged batches after this long without an acknowledgement"
    )
    ack_timeout_s: float = Field(
        default=120.0, gt=0, description="how long a finished actor waits for its last batches to be acknowledged"
    )


class ActorSettings(
    ActorTuning, RunLengthSettings, FleetModeSettings, LearningModeSettings, ExperimentSettings, ServiceSettings
):
    """An actor emulates one embedded device: it acts under sampled deadlines and streams transitions."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ACTOR_")

    actor_id: str = Field(default="orin-0", description="unique actor id (key chunk: letters, digits, - _ .)")
    device: DeviceName = Field(default="orin", description=f"device profile: {DEVICE_CHOICES}")
    actor_index: int = Field(default=0, ge=0, description="this actor's index, for splitting the tasks")
    n_actors: int = Field(default=1, ge=1, description="number of actors sharing the task set")

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")
