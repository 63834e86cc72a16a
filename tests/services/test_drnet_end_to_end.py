"""drnet through the whole fleet: budget + learner + two actors over real Zenoh peers and Meta-World."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_end_to_end import make_fleet, run_fleet

from modec.emulation.devices import device_index
from modec.reporting.telemetry import RecordingTelemetry
from services.budget.service import BudgetService
from services.budget.settings import BudgetSettings

STEPS, SAMPLES = 300, 100
# cells of 64 and 128 (the seed's 128 and 256 train 4x slower here): a full decision is 9.3 ms on
# Orin and 27.8 on Nano, the smallest 0.6 of it; constraints from 0.66 to 1.05 of the full network
# on each device span every usage from none to all conv branches
DRNET = {"cell_widths": (64, 128), "head_hidden": (64,), "latency_samples": SAMPLES}
BUDGET = "uniform:0.66x:1.05x"


def test_drnet_trains_end_to_end_and_follows_the_constraint_once_each_table_is_fitted(
    zenoh_mesh, tmp_path: Path
) -> None:
    budget, learner, actors, _ = make_fleet(zenoh_mesh, tmp_path, steps=STEPS, policy="drnet", drnet=DRNET)
    settings = BudgetSettings(
        run_id="e2e", out=tmp_path, seed=3, rerun=False, budget_presets={"orin": BUDGET, "nano": BUDGET}
    )
    budget = BudgetService(settings, budget.transport, RecordingTelemetry())
    summaries, learner_summary, budget_summary = run_fleet(budget, learner, actors)
    assert budget_summary["presets"] == {"orin-0": BUDGET, "nano-1": BUDGET}
    sent = sum(s["transitions_sent"] for s in summaries)
    assert sent == 2 * STEPS and learner_summary["transitions_received"] == sent
    assert learner_summary["transitions_rejected"] == 0 and learner_summary["updates_by_schedule"]["drnet"] > 0
    assert all(s["weight_versions_applied"] >= 3 for s in summaries)
    # each device's latency table was fitted once, from that device's own samples
    tables = learner_summary["latency_tables"]
    assert set(tables) == {"orin", "nano"} and all(t["samples"] == SAMPLES and t["fits"] == 1 for t in tables.values())
    assert tables["nano"]["cell1_branch_ms"] > 2 * tables["orin"]["cell1_branch_ms"] > 0  # Nano is 3x Orin

    replay = learner.replay
    for device in ("orin", "nano"):
        rows = (replay["device_id"] == device_index(device)) & (replay["env_step"] >= STEPS - 100)
        constraint, fraction = replay["constraint_ms"][rows], replay["executed_fraction"][rows]
        misses = replay["deadline_miss"][rows]
        # after the fit: deadlines are met, and the conv branches run follow the constraint
        assert misses.mean() <= 0.1, (device, misses.mean())
        assert np.corrcoef(constraint, fraction)[0, 1] > 0.7, device
        low, high = constraint < np.quantile(constraint, 0.3), constraint > np.quantile(constraint, 0.7)
        assert fraction[high].mean() > fraction[low].mean() + 0.3, device
        # in its sampling phase every usage was run
        early = (replay["device_id"] == device_index(device)) & (replay["env_step"] < SAMPLES)
        assert replay["executed_fraction"][early].min() < 0.2 and replay["executed_fraction"][early].max() > 0.8
