"""Settings of the learner (env prefix MODEC_LEARNER_)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import SettingsConfigDict

from modec.settings import (
    ExperimentSettings,
    LearningModeSettings,
    ServiceSettings,
    TrainingEvalGroup,
    TrainingSettings,
)


class LearnerTuning(BaseModel):
    """Settings only the learner reads (``modec up --learner.<name>``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    credit_chunk: int = Field(default=128, ge=1, description="env steps granted to an actor at a time")
    max_updates_per_loop: int = Field(default=8, ge=1, description="updates between two looks at the network")
    max_train_pass_s: float = Field(
        default=0.25,
        gt=0,
        description="longest run of updates (after one of each schedule) before the loop's other work (stats, acks)",
    )
    stats_every_s: float = Field(default=1.0, gt=0, description="how often to publish stats and log system metrics")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads in this process")
    checkpoint_every_s: float = Field(
        default=60.0,
        gt=0,
        description="longest time between two checkpoints (the replay log is written as batches come)",
    )
    replay_log_fsync: bool = Field(
        default=False,
        description="fsync the replay log at every batch: what is acknowledged survives a power loss, not only a kill",
    )
    transition_queue: int = Field(
        default=512, ge=1, description="transition batches waiting at most; past it they are dropped (and resent)"
    )
    restart_debt_spread: float = Field(
        default=4.0,
        ge=0,
        description="a restart's debt of updates (offline steps, updates lost since the checkpoint) is paid while "
        "the fleet collects: its credit check forgives it at first, one step less per this many steps collected "
        "(0: the fleet waits until it is paid)",
    )
    ack_every_s: float = Field(default=0.2, gt=0, description="how often the learner acknowledges persisted batches")
    # float32 by default: on loopback float16 did not change how soon weights reach the actors
    # (p99 48.0 against 47.1 to 50.9 ms), so the exact wire stays the default (issue 9)
    weights_wire: Literal["float32", "float16"] = Field(
        default="float32",
        description="how published weights travel: float16 halves the bytes (the learner keeps float32)",
    )


class LearnerSettings(
    LearnerTuning, TrainingEvalGroup, TrainingSettings, LearningModeSettings, ExperimentSettings, ServiceSettings
):
    """The learner trains the policy on every actor's transitions and publishes its weights."""

    model_config = SettingsConfigDict(env_prefix="MODEC_LEARNER_")

    resume: bool = Field(default=True, description="resume from the run folder's checkpoint when there is one")
