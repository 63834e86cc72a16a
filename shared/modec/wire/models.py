"""One pydantic model per message on the wire, each with a kind tag and a schema version."""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from modec.wire.arrays import Array

MAX_COUNT = 2**53  # counters stay exact as floats and far from int64 overflow
KiB = 1024
MiB = 1024 * KiB


class Message(BaseModel):
    """Base of every wire message."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    KIND: ClassVar[str] = "message"
    SCHEMA_VERSION: ClassVar[int] = 1
    MAX_BYTES: ClassVar[int] = 64 * KiB

    schema_version: int = Field(default=1, strict=True)

    @classmethod
    def max_bytes(cls) -> int:
        return cls.MAX_BYTES

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, value: int) -> int:
        if value != cls.SCHEMA_VERSION:
            raise ValueError(f"schema version {value}; this build speaks {cls.SCHEMA_VERSION}")
        return value


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


NON_NEGATIVE_COLUMNS = ("env_step", "task_id", "policy_version")
MAX_COLUMNS = 64


class TransitionBatch(Message):
    """Consecutive transitions of one actor, column-wise (row i of every array is one step).

    ``columns`` follow the policy's :class:`modec.transitions.TransitionSpec`; this model checks
    what holds for every spec (same row count, finite floats, non-negative counters) and the
    learner checks the names, dtypes and shapes against its spec.
    """

    KIND: ClassVar[str] = "transition_batch"
    SCHEMA_VERSION: ClassVar[int] = 3
    MAX_BYTES: ClassVar[int] = 16 * MiB

    schema_version: int = Field(default=3, strict=True)
    kind: Literal["transition_batch"] = "transition_batch"
    actor_id: str
    incarnation: str = Field(min_length=1, max_length=64, description="this run of the actor process")
    device: str
    policy: str = Field(min_length=1, max_length=64, description="the policy whose spec the columns follow")
    seq: int = Field(ge=0, le=MAX_COUNT, description="batch sequence number per actor incarnation, from 0, no gaps")
    resend_from: int = Field(
        default=0,
        ge=0,
        le=MAX_COUNT,
        description="the oldest seq the actor still holds: every earlier batch was acknowledged or dropped",
    )
    sent_at: float = Field(allow_inf_nan=False, description="unix time (s) at publication, for transport latency")
    collected_at: float | None = Field(
        default=None,
        allow_inf_nan=False,
        description="unix time (s) the oldest row was collected (its step ended): collect-to-replay latency",
    )
    columns: dict[str, Array] = Field(description="one array per transition column, rows first")

    @property
    def size(self) -> int:
        return int(self.columns["reward"].shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @model_validator(mode="after")
    def _consistent(self) -> TransitionBatch:
        if not 0 < len(self.columns) <= MAX_COLUMNS:
            raise ValueError(f"a batch has 1 to {MAX_COLUMNS} columns, got {len(self.columns)}")
        reward = self.columns.get("reward")
        if self.resend_from > self.seq:
            raise ValueError(f"resend_from {self.resend_from} is past the batch's own seq {self.seq}")
        if reward is None or reward.ndim != 1 or reward.shape[0] < 1:
            raise ValueError("reward must be a non-empty 1-d array")
        n = reward.shape[0]
        for name, array in self.columns.items():
            if array.ndim < 1 or array.shape[0] != n:
                raise ValueError(f"{name} has shape {array.shape}, expected {n} rows")
            if array.dtype.kind == "f" and not np.isfinite(array).all():
                raise ValueError(f"{name} contains NaN or infinity")
            if name in NON_NEGATIVE_COLUMNS and (array < 0).any():
                raise ValueError(f"{name} must be >= 0")
        return self


class Weights(Message):
    """A policy's parameters as safetensors bytes; versions only ever increase."""

    KIND: ClassVar[str] = "weights"
    MAX_BYTES: ClassVar[int] = 256 * MiB

    kind: Literal["weights"] = "weights"
    learner_started_at: float = Field(
        allow_inf_nan=False, description="unix time the publishing learner process started: orders restarts"
    )
    version: int = Field(ge=0, description="increases within one learner incarnation")
    learner_step: int = Field(ge=0)
    policy: str
    published_at: float = Field(allow_inf_nan=False)
    tensors: bytes = Field(min_length=8, description="safetensors serialisation of the state dict")


class Credits(Message):
    """Flow control and acknowledgement, to one actor incarnation (cumulative, so idempotent).

    ``granted_env_steps``: the total env steps the actor may have taken so far. ``acked_seq``:
    every batch numbered below it is persisted in the learner's replay log (the actor may forget
    them). ``learner_started_at`` tells a restarted learner from its predecessor.
    """

    KIND: ClassVar[str] = "credits"
    SCHEMA_VERSION: ClassVar[int] = 2

    schema_version: int = Field(default=2, strict=True)
    kind: Literal["credits"] = "credits"
    actor_id: str
    incarnation: str = Field(min_length=1, max_length=64, description="the actor incarnation granted to")
    granted_env_steps: int = Field(ge=0, le=MAX_COUNT)
    acked_seq: int = Field(default=0, ge=0, le=MAX_COUNT, description="batches below this seq are persisted")
    learner_started_at: float = Field(default=0.0, allow_inf_nan=False, description="the granting learner's start")


class BudgetRequest(Message):
    """An actor asks the budget service for its next constraint samples."""

    KIND: ClassVar[str] = "budget_request"

    kind: Literal["budget_request"] = "budget_request"
    actor_id: str
    device: str
    start_seq: int = Field(ge=0, le=MAX_COUNT)
    count: int = Field(ge=1, le=65536)
    full_latency_ms: float = Field(gt=0, description="the device's full-network latency, for relative presets")

    @field_validator("full_latency_ms")
    @classmethod
    def _finite_latency(cls, value: float) -> float:
        return _finite("full_latency_ms", value)


class BudgetChunk(Message):
    """Constraint samples for one actor, numbered from ``start_seq``."""

    KIND: ClassVar[str] = "budget_chunk"
    MAX_BYTES: ClassVar[int] = 1 * MiB

    kind: Literal["budget_chunk"] = "budget_chunk"
    actor_id: str
    preset: str
    resample: Literal["step", "episode"]
    start_seq: int = Field(ge=0)
    constraints_ms: Array

    @field_validator("constraints_ms")
    @classmethod
    def _positive(cls, value: np.ndarray) -> np.ndarray:
        if value.ndim != 1 or value.dtype.name != "float32" or value.size == 0:
            raise ValueError("constraints_ms must be a non-empty 1-d float32 array")
        if not (np.isfinite(value).all() and (value > 0).all()):
            raise ValueError("constraints_ms must be finite and positive")
        return value


class ActorStats(Message):
    """An actor's running totals, published periodically and once more when it finishes."""

    KIND: ClassVar[str] = "actor_stats"

    kind: Literal["actor_stats"] = "actor_stats"
    actor_id: str = Field(min_length=1, max_length=64)
    incarnation: str = Field(min_length=1, max_length=64, description="this run of the actor process")
    device: str
    env_step: int = Field(ge=0, le=MAX_COUNT)
    target_env_steps: int = Field(ge=0, le=MAX_COUNT)
    episodes: int = Field(ge=0, le=MAX_COUNT)
    transitions_sent: int = Field(ge=0, le=MAX_COUNT)
    deadline_misses: int = Field(ge=0, le=MAX_COUNT)
    budget_default_steps: int = Field(ge=0, le=MAX_COUNT)
    policy_version: int = Field(ge=-1, le=MAX_COUNT, description="-1 before the first weights")
    success_rate: float = Field(ge=0, le=1)
    done: bool = False


class LearnerStats(Message):
    """The learner's running totals, published periodically."""

    KIND: ClassVar[str] = "learner_stats"

    kind: Literal["learner_stats"] = "learner_stats"
    learner_step: int = Field(ge=0)
    transitions_received: int = Field(ge=0, description="all received, before a resume included")
    transitions_received_session: int = Field(ge=0, description="received by this learner process")
    transitions_rejected: int = Field(ge=0)
    updates: int = Field(ge=0)
    updates_due: int = Field(ge=0, description="updates the replay ratio asks for, given what was received")
    policy_version: int = Field(ge=0)
    updates_per_s: float = Field(ge=0, allow_inf_nan=False)
    phase: str = Field(default="", max_length=256, description="what the policy's learner is learning now")
    evaluation_waiting: bool = Field(
        default=False, description="an evaluation is due, or the newest one asked for has not reported yet"
    )


class EvalRequest(Message):
    """The learner asks for a deterministic evaluation of one weights version (the weights travel along)."""

    KIND: ClassVar[str] = "eval_request"
    MAX_BYTES: ClassVar[int] = 256 * MiB

    kind: Literal["eval_request"] = "eval_request"
    learner_started_at: float = Field(allow_inf_nan=False)
    version: int = Field(ge=0)
    env_steps: int = Field(ge=0, le=MAX_COUNT, description="transitions the learner had received")
    tensors: bytes = Field(min_length=8, description="safetensors serialisation of the acting network")


class EvalReport(Message):
    """What an evaluation of one weights version gave."""

    KIND: ClassVar[str] = "eval_report"

    kind: Literal["eval_report"] = "eval_report"
    learner_started_at: float = Field(allow_inf_nan=False)
    version: int = Field(ge=0)
    env_steps: int = Field(ge=0, le=MAX_COUNT)
    episodes: int = Field(ge=1)
    success_rate: float = Field(ge=0, le=1)
    success_lo: float = Field(default=0.0, ge=0, le=1, description="95% Wilson interval of success_rate, low end")
    success_hi: float = Field(default=1.0, ge=0, le=1, description="its high end (0 to 1: not known)")
    mean_return: float = Field(allow_inf_nan=False)
    miss_rate: float = Field(ge=0, le=1)

    @model_validator(mode="after")
    def _interval_holds_the_rate(self) -> EvalReport:
        if not self.success_lo <= self.success_rate <= self.success_hi:
            raise ValueError(
                f"success interval [{self.success_lo}, {self.success_hi}] must hold success_rate {self.success_rate}"
            )
        return self


# ---------------------------------------------------------------------- continual learning from demonstration
MAX_DEMO_POINTS = 1000  # points of one demonstration's time grid (modec.clfd.demos resamples to 50)
MAX_GENERATOR_TASKS = 64
META_WORLD_STEPS = 500  # Meta-World's episode limit: no demonstration spans more env steps


def _float32(name: str, value: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    """``value`` if it is a finite float32 array of ``shape`` (None: any length), else ValueError naming ``name``."""
    if value.dtype.name != "float32" or value.ndim != len(shape):
        raise ValueError(f"{name} must be a {len(shape)}-d float32 array, got {value.ndim}-d {value.dtype.name}")
    if any(want is not None and got != want for got, want in zip(value.shape, shape, strict=True)):
        raise ValueError(f"{name} must have shape {shape} (None: any), got {value.shape}")
    if not np.isfinite(value).all():
        raise ValueError(f"{name} contains NaN or infinity")
    return value


class Demonstration(Message):
    """One successful scripted-expert demonstration of one task (:mod:`modec.clfd.demos`), actor -> CLfD learner.

    ``positions`` are the hand's, goal-relative (hand minus goal, metres), on the normalised ``time`` grid from 0
    to 1; ``goal`` is the episode's goal in the world frame; ``steps`` the env steps the grid's [0, 1] spans.
    """

    KIND: ClassVar[str] = "demonstration"
    MAX_BYTES: ClassVar[int] = 256 * KiB

    kind: Literal["demonstration"] = "demonstration"
    actor_id: str = Field(min_length=1, max_length=64)
    incarnation: str = Field(min_length=1, max_length=64, description="this run of the demonstrator process")
    task: str = Field(min_length=1, max_length=64, description="the Meta-World task name")
    seq: int = Field(ge=0, le=MAX_COUNT, description="demonstration number per actor incarnation, from 0")
    positions: Array = Field(description="(T, 3) float32, hand minus goal (m)")
    time: Array = Field(description="(T,) float32, normalised time, 0 first, 1 last, increasing")
    goal: Array = Field(description="(3,) float32, the goal in the world frame (m)")
    steps: int = Field(ge=1, le=META_WORLD_STEPS, description="env steps the demonstration spans")
    success_step: int = Field(ge=1, le=META_WORLD_STEPS, description="first env step Meta-World reported success")
    gripper: float = Field(ge=-1, le=1, allow_inf_nan=False, description="the expert's mean gripper effort")

    @model_validator(mode="after")
    def _consistent(self) -> Demonstration:
        positions = _float32("positions", self.positions, (None, 3))
        time = _float32("time", self.time, (positions.shape[0],))
        _float32("goal", self.goal, (3,))
        if not 2 <= positions.shape[0] <= MAX_DEMO_POINTS:
            raise ValueError(f"a demonstration has 2 to {MAX_DEMO_POINTS} points, got {positions.shape[0]}")
        if time[0] != 0 or time[-1] != 1 or not (np.diff(time) > 0).all():
            raise ValueError("time must increase strictly from 0 to 1")
        return self


class GeneratorTask(BaseModel):
    """One task of a learned trajectory generator: what a driver needs to map the hand to the field's states."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    name: str = Field(min_length=1, max_length=64, description="the Meta-World task name")
    goal_position: Array = Field(
        description="(demos, 3) float64: the fitted preprocessing's origins (each demonstration's final point)"
    )
    position_scale: float = Field(gt=0, allow_inf_nan=False, description="the preprocessing's position divisor (m)")
    duration_steps: float = Field(gt=0, le=META_WORLD_STEPS, description="env steps the time grid's [0, 1] spans")
    gripper: float = Field(ge=-1, le=1, allow_inf_nan=False, description="gripper effort to apply throughout")

    @field_validator("goal_position")
    @classmethod
    def _origins(cls, value: np.ndarray) -> np.ndarray:
        if value.dtype.name != "float64" or value.ndim != 2 or value.shape[1] != 3 or value.shape[0] < 1:
            raise ValueError(f"goal_position must be a (demos >= 1, 3) float64 array, got {value.shape} {value.dtype}")
        if not np.isfinite(value).all():
            raise ValueError("goal_position contains NaN or infinity")
        return value


class GeneratorWeights(Message):
    """The CLfD learner's trajectory generator: a hypernetwork and every task learned so far; versions increase."""

    KIND: ClassVar[str] = "generator_weights"
    MAX_BYTES: ClassVar[int] = 64 * MiB

    kind: Literal["generator_weights"] = "generator_weights"
    learner_started_at: float = Field(allow_inf_nan=False, description="unix time the publishing learner started")
    version: int = Field(ge=1, le=MAX_COUNT, description="one more per task learned")
    published_at: float = Field(allow_inf_nan=False)
    method: Literal["euler", "rk4"] = Field(description="the ODE step the field was trained with")
    config: str = Field(min_length=2, max_length=64 * KiB, description="JSON of modec.clfd.config.config_to_dict")
    tasks: list[GeneratorTask] = Field(min_length=1, max_length=MAX_GENERATOR_TASKS, description="task id order")
    tensors: bytes = Field(min_length=8, description="safetensors serialisation of the hypernetwork's state dict")

    @field_validator("tasks")
    @classmethod
    def _distinct(cls, value: list[GeneratorTask]) -> list[GeneratorTask]:
        names = [t.name for t in value]
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be distinct, got {names}")
        return value
