"""Every Zenoh key expression of the system, built in one place (docs/design.md, decision 1).

All keys live under ``modec/<run_id>/``. Services never write a key by hand: they call these.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "modec"
_CHUNK = re.compile(r"[A-Za-z0-9_\-.]+")


def check_chunk(value: str, what: str) -> str:
    """Return ``value`` if it is a single safe key chunk, else raise ValueError naming ``what``."""
    if not _CHUNK.fullmatch(value):
        raise ValueError(f"{what} {value!r} must be non-empty and use only letters, digits, '_', '-' or '.'")
    return value


@dataclass(frozen=True)
class Keys:
    """Key builder for one run."""

    run_id: str

    def __post_init__(self) -> None:
        check_chunk(self.run_id, "run_id")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    # budget service -> actor
    def budget(self, actor_id: str) -> str:
        return f"{self.prefix}/budget/{check_chunk(actor_id, 'actor_id')}"

    def budget_all(self) -> str:
        return f"{self.prefix}/budget/*"

    # actor -> learner
    def transitions(self, actor_id: str) -> str:
        return f"{self.prefix}/actor/{check_chunk(actor_id, 'actor_id')}/transitions"

    def transitions_all(self) -> str:
        return f"{self.prefix}/actor/*/transitions"

    def actor_stats(self, actor_id: str) -> str:
        return f"{self.prefix}/actor/{check_chunk(actor_id, 'actor_id')}/stats"

    def actor_stats_all(self) -> str:
        return f"{self.prefix}/actor/*/stats"

    # learner -> actors
    def weights(self) -> str:
        return f"{self.prefix}/learner/weights"

    def credits(self, actor_id: str) -> str:
        return f"{self.prefix}/learner/credits/{check_chunk(actor_id, 'actor_id')}"

    def learner_stats(self) -> str:
        return f"{self.prefix}/learner/stats"

    # learner <-> evaluator (evaluation during training)
    def eval_request(self) -> str:
        return f"{self.prefix}/learner/eval_request"

    def eval_report(self) -> str:
        return f"{self.prefix}/evaluator/report"

    # continual learning from demonstration: demonstrator actors -> CLfD learner -> driver actors
    def demonstrations(self, actor_id: str) -> str:
        return f"{self.prefix}/actor/{check_chunk(actor_id, 'actor_id')}/demonstrations"

    def demonstrations_all(self) -> str:
        return f"{self.prefix}/actor/*/demonstrations"

    def generator_weights(self) -> str:
        return f"{self.prefix}/learner/generator"

    # presence
    def alive(self, service: str, instance: str) -> str:
        return f"{self.prefix}/alive/{check_chunk(service, 'service')}/{check_chunk(instance, 'instance')}"

    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"


def actor_id_of(key: str) -> str:
    """The actor id inside an ``actor/<actor_id>/...`` or ``.../<actor_id>`` key."""
    parts = key.split("/")
    if len(parts) >= 4 and parts[2] == "actor":
        return parts[3]
    return parts[-1]
