"""What every adaptive policy's own settings share: how its choices learn each device's latency.

Each policy's settings are one frozen model (``--<policy>.*``) laid over a named preset
(``--<policy>-preset``): ``small`` (the default, sized for this machine) and ``paper`` (the seed's
values where it gives them). The base network's SAC settings are ``--sac.*`` for every policy.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from modec.errors import ConfigError


class PolicyConfig(BaseModel):
    """Base of a baseline's settings; subclasses add their own fields and fill ``PRESETS``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    POLICY: ClassVar[str] = ""
    PRESETS: ClassVar[dict[str, PolicyConfig]] = {}

    latency_samples: int = Field(
        default=1_000, ge=16, description="a device's latency samples before its options' bounds are fitted"
    )
    latency_quantile: float = Field(
        default=0.97, gt=0.5, lt=1, description="each option's bound keeps this share of its samples within it"
    )
    latency_refit_every: int = Field(
        default=5_000, ge=0, description="refit a device's bounds after this many of its new steps; 0 = never"
    )

    @classmethod
    def preset(cls, name: str) -> PolicyConfig:
        if name not in cls.PRESETS:
            raise ConfigError(f"unknown {cls.POLICY} preset {name!r}; choose one of {sorted(cls.PRESETS)}")
        return cls.PRESETS[name]


__all__ = ["PolicyConfig"]
