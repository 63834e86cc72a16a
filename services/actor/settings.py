"""Settings of one actor (env prefix MODEC_ACTOR_)."""

from __future__ import annotations

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.keys import check_chunk
from modec.policies.networks import ModularNetConfig
from modec.settings import DeviceName, PolicyName, ServiceSettings, TaskSet


class ActorSettings(ServiceSettings):
    """An actor emulates one embedded device: it acts under sampled deadlines and streams transitions."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ACTOR_")

    actor_id: str = Field(default="orin-0", description="unique actor id (key chunk: letters, digits, - _ .)")
    device: DeviceName = Field(default="orin", description="device profile: nano, xavier, orin or host")
    policy: PolicyName = Field(default="static", description="policy name (static; the others plug in later)")
    tasks: TaskSet = Field(default="seed10", description="task set: seed10, mt10, mt50 or a comma list of tasks")
    actor_index: int = Field(default=0, ge=0, description="this actor's index, for splitting the tasks")
    n_actors: int = Field(default=1, ge=1, description="number of actors sharing the task set")
    steps: int = Field(default=2000, ge=1, description="environment steps to take, then stop")
    max_episode_steps: int = Field(default=500, ge=1, description="episode length (Meta-World: 500)")
    transition_batch: int = Field(default=64, ge=1, description="transitions per message")
    transition_max_delay_ms: float = Field(default=50.0, gt=0, description="longest a transition waits to be sent")
    default_constraint_ms: float | None = Field(
        default=None,
        gt=0,
        description="constraint used until the budget service answers (default: device's full latency)",
    )
    flow_control: bool = Field(default=True, description="wait for the learner's credits before stepping")
    realtime: bool = Field(
        default=False,
        description="pace steps to the emulated clock (one control period = the constraint)",
    )
    weights_timeout_s: float = Field(default=120.0, gt=0, description="how long to wait for the first weights")
    stats_every_s: float = Field(default=1.0, gt=0, description="how often to publish stats and flush metrics")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads in this process")
    net: ModularNetConfig = Field(
        default_factory=ModularNetConfig,
        description="policy network sizes (must match the learner)",
    )

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")
