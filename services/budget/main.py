"""Process entry of the budget service: ``modec budget``."""

from __future__ import annotations

from modec.runtime import run_process
from modec.sources import Loaded
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings


def run(loaded: Loaded[BudgetSettings] | BudgetSettings) -> int:
    loaded = loaded if isinstance(loaded, Loaded) else Loaded(loaded)
    return run_process(loaded, "budget", "main", BudgetService)
