"""Process entry of the actor service: ``modec actor``."""

from __future__ import annotations

from modec.runtime import run_process
from services.actor.service import ActorService
from services.actor.settings import ActorSettings


def run(settings: ActorSettings) -> int:
    instance = settings.actor_id
    return run_process(settings, "actor", instance, ActorService)
