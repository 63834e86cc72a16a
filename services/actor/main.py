"""Process entry of the actor service: ``modec actor``."""

from __future__ import annotations

from modec.runtime import run_process
from modec.sources import Loaded
from services.actor.service import ActorService
from services.actor.settings import ActorSettings


def run(loaded: Loaded[ActorSettings] | ActorSettings) -> int:
    loaded = loaded if isinstance(loaded, Loaded) else Loaded(loaded)
    settings = loaded.settings
    return run_process(loaded, "actor", settings.actor_id, ActorService)
