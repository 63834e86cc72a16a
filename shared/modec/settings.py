"""Settings shared by every service: run identity, output folder, Zenoh and Rerun."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from modec.keys import check_chunk
from modec.transport import Mode


class ZenohSettings(BaseModel):
    """How this process joins the Zenoh network."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode = Field(default="peer", description="peer (embedded default), client (to a router) or router")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to")


class RunSettings(BaseSettings):
    """Identity and outputs of the run a process belongs to."""

    model_config = SettingsConfigDict(extra="forbid", env_nested_delimiter="__", frozen=True)

    run_id: str = Field(default="default", description="run id: Zenoh key prefix and Rerun recording id")
    out: Path | None = Field(default=None, description="run folder (default runs/<run_id>)")
    seed: int = Field(default=0, ge=0, description="master seed")
    rerun_url: str | None = Field(
        default=None,
        description="stream to a Rerun viewer (rerun+http://host:9876/proxy) instead of .rrd files",
    )
    rerun: bool = Field(default=True, description="log to Rerun at all")

    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")

    @field_validator("run_id")
    @classmethod
    def _run_id(cls, value: str) -> str:
        return check_chunk(value, "run_id")

    @property
    def folder(self) -> Path:
        return self.out if self.out is not None else Path("runs") / self.run_id


class ServiceSettings(RunSettings):
    """A service's run identity plus how it joins the Zenoh network (each service extends it)."""

    zenoh: ZenohSettings = Field(default_factory=ZenohSettings, description="Zenoh session")


def check_tasks(value: str) -> str:
    """A task-set setting that names real tasks (ConfigError listing the choices otherwise)."""
    from modec.envs import resolve_tasks

    resolve_tasks(value)
    return value


def check_policy(value: str) -> str:
    from modec.policies import get_builder

    get_builder(value)
    return value


def check_sac_preset(value: str) -> str:
    from modec.sac.config import SACConfig

    SACConfig.preset(value)
    return value


def check_device(value: str) -> str:
    from modec.devices import get_profile

    get_profile(value)
    return value


def check_budget_preset(value: str) -> str:
    from modec.budget import get_preset

    get_preset(value)
    return value


# Setting types that check their value when the settings are built (fail fast, say what to change).
TaskSet = Annotated[str, AfterValidator(check_tasks)]
PolicyName = Annotated[str, AfterValidator(check_policy)]
SacPreset = Annotated[str, AfterValidator(check_sac_preset)]
DeviceName = Annotated[str, AfterValidator(check_device)]
BudgetPresetName = Annotated[str, AfterValidator(check_budget_preset)]
