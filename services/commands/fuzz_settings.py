"""``modec fuzz``'s settings and the constants of its harness."""

from __future__ import annotations

import ipaddress
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.settings import CommandSettings, TaskSet

NET = {"hidden": 32, "routing_hidden": 32, "head_hidden": [64]}
ACTOR, FUZZ_ACTOR, EVALUATOR = "orin-0", "fuzz-0", "evaluator"
SERVICES = ("budget", "learner", "actor", "evaluator")
MARK = 10**15  # a count no real message carries: a hostile payload kept shows it
LATER = 100.0  # hostile weights claim a learner started this much later (within the clock skew allowed)
REPORT_VERSION, VALID_VERSION, SENTINEL_VERSION = 10**6, 10**6 + 1, 10**7
CHUNK = 100  # payloads sent before waiting for the receiver to take them (its queue holds 512)
LAST = ("weights", "eval_request")  # NaN weights stop the actor and the evaluator: fuzzed last
PRIMED = 4  # valid batches taken before the fuzz, replayed by the "replay" family
EXTRA_FAMILIES = ("replay",)  # exact copies of batches the learner already took


class FuzzSettings(CommandSettings):
    """Send hostile payloads to the running services; check each is counted, logged and dropped."""

    model_config = SettingsConfigDict(env_prefix="MODEC_FUZZ_")

    cases: int = Field(default=10_000, ge=1, le=10_000_000, description="hostile payloads in all, over every key")
    out: Path = Field(default=Path("runs/fuzz"), description="folder for fuzz.json, fuzz.log and the services' run")
    families: list[str] = Field(
        default=[], description="fuzz families to send (modec.wire.fuzz.FAMILIES, replay); empty: all"
    )
    seed: int = Field(default=0, ge=0, description="seed of the draws: the same seed sends the same payloads")
    tasks: TaskSet = Field(default="reach-v3", description="task set of the services under test")
    max_depth: int = Field(default=100_000, ge=2, le=10_000_000, description="deepest nesting sent")
    settle_s: float = Field(default=60.0, gt=0, description="longest wait for the services to take one key's payloads")
    quiet_s: float = Field(
        default=2.0, gt=0, description="nothing more taken for this long: a key's remaining payloads went uncounted"
    )
    host: str = Field(default="127.0.0.1", description="loopback address the Zenoh peers listen on")

    @field_validator("host")
    @classmethod
    def _an_address(cls, value: str) -> str:
        try:
            ipaddress.ip_address(value)
        except ValueError as exc:
            raise ValueError(f"host {value!r} must be an IP address such as 127.0.0.1") from exc
        return value

    @field_validator("families")
    @classmethod
    def _known_families(cls, value: list[str]) -> list[str]:
        from modec.wire.fuzz import FAMILIES

        unknown = sorted(set(value) - set(FAMILIES) - set(EXTRA_FAMILIES))
        if unknown:
            raise ValueError(f"unknown families {unknown}; choose from {', '.join((*FAMILIES, *EXTRA_FAMILIES))}")
        return value
