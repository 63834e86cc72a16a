"""Settings of the CLfD services (``modec clfd learner | demonstrator | driver``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.clfd.config import ClfdConfig, HypernetConfig, NodeConfig, SNodeConfig, TrainConfig
from modec.clfd.demos import (
    DEFAULT_TASKS,
    DemoConfig,
)
from modec.errors import ConfigError
from modec.settings import DeviceName, ServiceSettings, TaskSet
from modec.wire.keys import check_chunk


class ClfdNetSettings(BaseModel):
    """The hypernetwork, its target and how each task is trained; small so a task trains in seconds here."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    hypernet: Literal["hn", "chn"] = Field(default="hn", description="hypernetwork: hn, or chn (chunked)")
    target: Literal["node", "snode"] = Field(default="snode", description="target: node, or snode (stable NODE)")
    task_emb_dim: int = Field(default=8, ge=1, description="task embedding size")
    hypernet_hidden: list[int] = Field(default=[64, 64], min_length=1, description="hypernetwork hidden widths")
    target_hidden: list[int] = Field(default=[32, 32], min_length=1, description="NODE / sNODE f_hat hidden widths")
    lyapunov_hidden: list[int] = Field(default=[32, 32], min_length=1, description="sNODE V (ICNN) hidden widths")
    chunk_size: int = Field(default=1024, ge=1, description="chunk size of a chn")
    iterations: int = Field(default=500, ge=1, description="training iterations per task (full batch)")
    lr: float = Field(
        default=1e-3,
        gt=0,
        description="Adam learning rate (3e-3 spiked on a second task here; the seed's 5e-5 needs 40k)",
    )
    beta: float = Field(default=5e-3, ge=0, description="weight of the continual regulariser (seed eq. 3.2)")
    method: Literal["euler", "rk4"] = Field(
        default="euler", description="ODE step in training and in the driver (rk4 costs 4 field evaluations)"
    )

    @field_validator("hypernet_hidden", "target_hidden", "lyapunov_hidden")
    @classmethod
    def _positive(cls, value: list[int]) -> list[int]:
        if any(w < 1 for w in value):
            raise ConfigError(f"hidden widths must be positive, got {value}")
        return value

    def config(self) -> ClfdConfig:
        """The :class:`~modec.clfd.config.ClfdConfig` of 3-d goal-relative hand positions."""
        hypernet = HypernetConfig(
            chunked=self.hypernet == "chn",
            task_emb_dim=self.task_emb_dim,
            hidden=tuple(self.hypernet_hidden),
            chunk_emb_dim=self.task_emb_dim,
            chunk_size=self.chunk_size,
        )
        target: NodeConfig | SNodeConfig
        if self.target == "node":
            target = NodeConfig(state_dim=3, hidden=tuple(self.target_hidden))
        else:
            target = SNodeConfig(
                state_dim=3, fhat_hidden=tuple(self.target_hidden), v_hidden=tuple(self.lyapunov_hidden)
            )
        return ClfdConfig(hypernet, target, TrainConfig(iterations=self.iterations, lr=self.lr, beta=self.beta))


class DemoSettings(BaseModel):
    """How a demonstration is recorded and accepted (:class:`modec.clfd.demos.DemoConfig`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    points: int = Field(default=50, ge=2, le=1000, description="points of each demonstration's time grid")
    max_episode_steps: int = Field(default=150, ge=2, le=500, description="steps of each expert episode")
    settle_m: float = Field(default=0.005, gt=0, description="a demonstration ends where the hand stays this close")
    max_offset_spread_m: float = Field(
        default=0.02, gt=0, description="refuse a task whose demonstrations end farther apart than this (m)"
    )

    def config(self) -> DemoConfig:
        return DemoConfig(self.points, self.max_episode_steps, self.settle_m, self.max_offset_spread_m)


class StreamTasks(BaseModel):
    tasks: TaskSet = Field(
        default=",".join(DEFAULT_TASKS), description="Meta-World tasks, in the order they are demonstrated"
    )
    demos_per_task: int = Field(default=5, ge=1, le=64, description="demonstrations the learner learns a task from")
    demo: DemoSettings = Field(default_factory=DemoSettings, description="demonstration recording")


class DriverTuning(BaseModel):
    device: DeviceName = Field(default="orin", description="the device the driver emulates: nano, xavier, orin, host")
    episodes: int = Field(default=10, ge=1, description="driver episodes, round-robin over the tasks")
    driver_max_episode_steps: int = Field(default=200, ge=1, le=500, description="steps of a driver episode")
    gain: float = Field(default=1.0, gt=0, description="action = gain x (waypoint - hand) / 1 cm, clipped")
    weights_timeout_s: float = Field(default=900.0, gt=0, description="how long the driver waits for every task")


class ClfdLearnerSettings(ServiceSettings):
    """The CLfD learner: learns each task once it has its demonstrations (env prefix MODEC_CLFD_LEARNER_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_LEARNER_")

    demos_per_task: int = Field(default=5, ge=1, le=64, description="demonstrations the learner learns a task from")
    demo: DemoSettings = Field(default_factory=DemoSettings, description="demonstration acceptance")
    net: ClfdNetSettings = Field(default_factory=ClfdNetSettings, description="networks and training")
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads")


class ClfdDemonstratorSettings(StreamTasks, ServiceSettings):
    """A demonstrator actor: streams expert demonstrations of its tasks (env prefix MODEC_CLFD_DEMONSTRATOR_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_DEMONSTRATOR_")

    actor_id: str = Field(default="demo-0", description="unique actor id (key chunk)")
    actor_index: int = Field(default=0, ge=0, description="this actor's index, for splitting the tasks")
    n_actors: int = Field(default=1, ge=1, description="demonstrators sharing the task set")
    learner_timeout_s: float = Field(default=120.0, gt=0, description="how long to wait for the learner to be up")

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")


class ClfdDriverSettings(DriverTuning, ServiceSettings):
    """The driver actor: the learned generator acts on an emulated device (env prefix MODEC_CLFD_DRIVER_)."""

    model_config = SettingsConfigDict(env_prefix="MODEC_CLFD_DRIVER_")

    actor_id: str = Field(default="driver-0", description="unique actor id (key chunk)")
    tasks: TaskSet = Field(default=",".join(DEFAULT_TASKS), description="the learned tasks to drive")
    default_constraint_ms: float | None = Field(
        default=None, gt=0, description="constraint until the budget service answers; none: the full latency"
    )
    torch_threads: int = Field(default=1, ge=1, description="torch CPU threads")

    @field_validator("actor_id")
    @classmethod
    def _actor_id(cls, value: str) -> str:
        return check_chunk(value, "actor_id")
