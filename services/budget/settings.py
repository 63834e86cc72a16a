"""Settings of the budget service (env prefix MODEC_BUDGET_)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from modec.settings import BudgetPresetName, ServiceSettings


class BudgetSettings(ServiceSettings):
    """The budget service samples each actor's inference-time constraints."""

    model_config = SettingsConfigDict(env_prefix="MODEC_BUDGET_")

    resample: Literal["step", "episode"] = Field(
        default="step", description="draw a new constraint every step or every episode"
    )
    resample_by: dict[str, Literal["step", "episode"]] = Field(
        default_factory=dict, description='resampling per actor id or device, e.g. {"nano": "episode"}'
    )
    presets: dict[str, BudgetPresetName] = Field(
        default_factory=dict,
        description='preset per actor id or device name, e.g. {"orin": "orin-10-2"}; others use the device default',
    )
    stats_every_s: float = Field(default=2.0, gt=0, description="how often to log counts")
