"""How a run learns (``--learning``) and the settings of learning from the expert (``--imitation.*``).

* ``sac``: SAC alone, the seed's Meta-World protocol.
* ``sac-bc``: SAC whose actor loss adds a behaviour-cloning term towards the expert's action of
  each row (``expert_action``): ``bc_weight`` times the squared distance of the policy's mean
  action from it, in units of the actor loss's own scale (1 + the minibatch's mean |Q|: TD3+BC
  scales its two terms by |Q|; the 1 keeps the term alive while the values are still near 0),
  decaying linearly to ``bc_final_weight`` over ``bc_decay_steps`` env steps of the run (the
  expert helps early and RL finishes).
* ``dagger``: the policy acts; on a share beta of each actor's steps the expert's action is
  executed instead (beta decays linearly from ``beta_start`` to ``beta_final`` over
  ``beta_decay_steps`` of that actor's steps); the acting network regresses on the expert's
  labels of every row (no critic), at ``ratio`` updates per env step of minibatch
  ``batch_size``, Adam at ``lr`` (decaying linearly to ``lr_final`` over ``lr_decay_steps`` env
  steps of the run, when ``lr_final`` is set), on the squared or the absolute distance (``loss``).
  The policy acts with its mean action (no exploration noise: what explores is the expert's
  mixing and the goals).

Whatever decides how much of a network runs (MoDeC's selector, D2NN's control nodes, DRNet's
routers, RL-AA's depth policy) keeps its own objective in every mode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from modec.errors import ConfigError

Learning = Literal["sac", "sac-bc", "dagger"]
LEARNING_MODES: tuple[str, ...] = ("sac", "sac-bc", "dagger")


def linear(start: float, end: float, steps: int, t: float) -> float:
    """``start`` at t = 0, ``end`` from t = ``steps`` on, linear between (``steps`` 0: ``end`` at once)."""
    if steps <= 0 or t >= steps:
        return end
    return start + (end - start) * max(t, 0.0) / steps


class ImitationConfig(BaseModel):
    """Settings of learning from the scripted expert (``--imitation.*``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    bc_weight: float = Field(default=1.0, ge=0, description="sac-bc: the BC term's weight at first (x (1 + mean |Q|))")
    bc_final_weight: float = Field(default=0.0, ge=0, description="sac-bc: the weight once decayed")
    bc_decay_steps: int = Field(default=30_000, ge=0, description="sac-bc: env steps of the run to decay over")
    beta_start: float = Field(default=1.0, ge=0, le=1, description="dagger: share of steps the expert acts at first")
    beta_final: float = Field(default=0.0, ge=0, le=1, description="dagger: the share once decayed")
    beta_decay_steps: int = Field(default=1_000, ge=0, description="dagger: an actor's env steps to decay beta over")
    ratio: float = Field(default=0.25, gt=0, description="dagger: regression updates per env step received")
    batch_size: int = Field(default=128, ge=1, description="dagger: minibatch of each regression update")
    lr: float = Field(default=1e-3, gt=0, description="dagger: Adam learning rate of the acting network at first")
    lr_final: float | None = Field(
        default=None, gt=0, description="dagger: the learning rate once decayed (null: lr, no decay)"
    )
    lr_decay_steps: int = Field(default=24_000, ge=0, description="dagger: env steps of the run to decay lr over")
    learning_starts: int = Field(default=500, ge=1, description="dagger: rows in the replay before regression starts")
    loss: Literal["l2", "l1"] = Field(
        default="l2",
        description="dagger: the regression's distance to the expert's action, squared (l2) or absolute (l1)",
    )

    @model_validator(mode="after")
    def _decay_goes_down(self) -> ImitationConfig:
        if self.bc_final_weight > self.bc_weight:
            raise ConfigError(
                f"imitation.bc_final_weight {self.bc_final_weight} > bc_weight {self.bc_weight}: the weight decays"
            )
        if self.beta_final > self.beta_start:
            raise ConfigError(f"imitation.beta_final {self.beta_final} > beta_start {self.beta_start}: beta decays")
        if self.lr_final is not None and self.lr_final > self.lr:
            raise ConfigError(f"imitation.lr_final {self.lr_final} > lr {self.lr}: the learning rate decays")
        return self

    def lr_at(self, env_steps: float) -> float:
        """DAgger's learning rate at ``env_steps`` of the run: ``lr`` decaying linearly to ``lr_final``."""
        return linear(self.lr, self.lr if self.lr_final is None else self.lr_final, self.lr_decay_steps, env_steps)

    def bc_weight_at(self, env_steps: float) -> float:
        return linear(self.bc_weight, self.bc_final_weight, self.bc_decay_steps, env_steps)

    def beta_at(self, actor_steps: float) -> float:
        return linear(self.beta_start, self.beta_final, self.beta_decay_steps, actor_steps)


@dataclass(frozen=True)
class LearningPlan:
    """A run's ``--learning`` and ``--imitation.*``, as the builders and learners take them."""

    mode: Learning = "sac"
    imitation: ImitationConfig = field(default_factory=ImitationConfig)

    @classmethod
    def of(cls, settings: object) -> LearningPlan:
        """The plan of a run's settings (``learning``, ``imitation``); SAC alone if they have none."""
        return cls(getattr(settings, "learning", "sac"), getattr(settings, "imitation", None) or ImitationConfig())

    @property
    def dagger(self) -> bool:
        return self.mode == "dagger"

    @property
    def bc(self) -> bool:
        return self.mode == "sac-bc"

    def sac_bc_weight(self, env_steps: float) -> float:
        """The BC weight of a SAC update at ``env_steps`` of the run (0 unless ``sac-bc``)."""
        return self.imitation.bc_weight_at(env_steps) if self.bc else 0.0


__all__ = ["LEARNING_MODES", "ImitationConfig", "Learning", "LearningPlan", "linear"]
