"""Process entry of the learner service: ``modec learner``."""

from __future__ import annotations

from modec.runtime import run_process
from services.learner.service import LearnerService
from services.learner.settings import LearnerSettings


def run(settings: LearnerSettings) -> int:
    instance = "main"
    return run_process(settings, "learner", instance, LearnerService)
