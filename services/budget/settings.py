"""Settings of the budget service (env prefix MODEC_BUDGET_)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.budget import PRESETS, get_preset
from modec.settings import ServiceSettings


class BudgetSettings(ServiceSettings):
    """The budget service samples each actor's inference-time constraints."""

    model_config = SettingsConfigDict(env_prefix="MODEC_BUDGET_")

    resample: Literal["step", "episode"] = Field(
        default="step", description="draw a new constraint every step or every episode"
    )
    presets: dict[str, str] = Field(
        default_factory=dict,
        description='preset per actor id or device name, e.g. {"orin": "orin-10-2"}; others use the device default',
    )
    stats_every_s: float = Field(default=2.0, gt=0, description="how often to log counts")

    @field_validator("presets")
    @classmethod
    def _known(cls, value: dict[str, str]) -> dict[str, str]:
        for name in value.values():
            if name not in PRESETS:
                get_preset(name)  # raises ConfigError naming the preset and the choices
        return value
