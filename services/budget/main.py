"""Process entry of the budget service: ``modec budget``."""

from __future__ import annotations

from modec.runtime import run_process
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings


def run(settings: BudgetSettings) -> int:
    instance = "main"
    return run_process(settings, "budget", instance, BudgetService)
