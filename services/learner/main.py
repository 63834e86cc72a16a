"""Process entry of the learner service: ``modec learner``."""

from __future__ import annotations

from modec.runtime import run_process
from modec.sources import Loaded
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings


def run(loaded: Loaded[LearnerSettings] | LearnerSettings) -> int:
    loaded = loaded if isinstance(loaded, Loaded) else Loaded(loaded)
    return run_process(loaded, "learner", "main", LearnerService)
