"""Settings of the budget service (env prefix MODEC_BUDGET_)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field
from pydantic_settings import SettingsConfigDict

from modec.settings import ConstraintSettings, ServiceSettings


class BudgetTuning(BaseModel):
    """Settings only the budget service reads (``modec up --budget.<name>``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stats_every_s: float = Field(default=2.0, gt=0, description="how often to log counts")


class BudgetSettings(BudgetTuning, ConstraintSettings, ServiceSettings):
    """The budget service samples each actor's inference-time constraints."""

    model_config = SettingsConfigDict(env_prefix="MODEC_BUDGET_")
