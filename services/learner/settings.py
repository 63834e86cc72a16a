"""Settings of the learner (env prefix MODEC_LEARNER_)."""

from __future__ import annotations

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from modec.policies.networks import ModularNetConfig
from modec.settings import PolicyName, SacPreset, ServiceSettings, TaskSet


class LearnerSettings(ServiceSettings):
    """The learner trains one policy with SAC on every actor's transitions and publishes its weights."""

    model_config = SettingsConfigDict(env_prefix="MODEC_LEARNER_")

    policy: PolicyName = Field(default="static", description="policy the actors run (static; the others plug in later)")
    tasks: TaskSet = Field(default="seed10", description="task set (fixes the observation's one-hot width)")
    sac_preset: SacPreset = Field(default="small", description="SAC hyper-parameters: paper, small or tiny")
    credit_chunk: int = Field(default=128, ge=1, description="env steps granted to an actor at a time")
    max_updates_per_loop: int = Field(default=8, ge=1, description="updates between two looks at the network")
    resume: bool = Field(default=True, description="resume from the run folder's checkpoint when there is one")
    stats_every_s: float = Field(default=1.0, gt=0, description="how often to publish stats and log system metrics")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads in this process")
    net: ModularNetConfig = Field(
        default_factory=ModularNetConfig, description="policy network sizes (must match the actors)"
    )
