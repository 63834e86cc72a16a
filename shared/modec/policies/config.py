"""What every policy's own settings share: one frozen model per policy, laid over named presets.

Each policy's settings are one :class:`PolicyConfig` subclass (``--<policy>.*``) with its presets
in ``PRESETS`` (``--<policy>-preset``; ``DEFAULT_PRESET`` when none is named): ``small`` (sized for
this machine) and ``paper`` (the seed's values where it gives them). The builder names the class
(:attr:`modec.policies.base.PolicyBuilder.config_class`) and the settings are built from the
registry. The base network's SAC settings are ``--sac.*`` for every policy.

:class:`LatencyTableConfig` adds how a policy that chooses among fixed execution options learns
each device's latency of them (the baselines' tables).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

from pydantic import BaseModel, ConfigDict, Field

from modec.errors import ConfigError


class PolicyConfig(BaseModel):
    """Base of a policy's own settings; subclasses add their fields and fill ``PRESETS``."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    POLICY: ClassVar[str] = ""
    PRESETS: ClassVar[Mapping[str, PolicyConfig]] = {}
    DEFAULT_PRESET: ClassVar[str] = "small"

    @classmethod
    def preset(cls, name: str) -> PolicyConfig:
        if name not in cls.PRESETS:
            raise ConfigError(f"unknown {cls.POLICY} preset {name!r}; choose one of {sorted(cls.PRESETS)}")
        return cls.PRESETS[name]


class LatencyTableConfig(PolicyConfig):
    """A policy whose choices learn each device's latency from that device's own samples."""

    latency_samples: int = Field(
        default=1_000, ge=16, description="a device's latency samples before its options' bounds are fitted"
    )
    latency_quantile: float = Field(
        default=0.97, gt=0.5, lt=1, description="each option's bound keeps this share of its samples within it"
    )
    latency_refit_every: int = Field(
        default=5_000, ge=0, description="refit a device's bounds after this many of its new steps; 0 = never"
    )


__all__ = ["LatencyTableConfig", "PolicyConfig"]
