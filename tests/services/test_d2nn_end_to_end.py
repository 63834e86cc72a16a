"""d2nn trained by the fleet: budget + learner + an Orin and a Nano actor over real Zenoh peers and
real Meta-World, in one pytest process."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_end_to_end import make_fleet, run_fleet

from modec.emulation.devices import device_index
from modec.reporting.telemetry import RecordingTelemetry
from services.budget.service import BudgetService

STEPS = 300
D2NN = {"latency_samples": 64, "control_batch": 64, "control_ratio": 0.05, "control_hidden": 64}
# the test's small network is cheap on every device: constraints between 72% of its full latency
# (about one module per layer) and 100% bind
CONSTRAINTS = {"orin": "uniform:0.72x:1.0x", "nano": "uniform:0.72x:1.0x"}


def test_d2nn_trains_end_to_end_latency_tables_control_and_regular_nodes(zenoh_mesh, tmp_path: Path) -> None:
    budget, learner, actors, telemetry = make_fleet(zenoh_mesh, tmp_path, steps=STEPS, policy="d2nn", d2nn=D2NN)
    settings = budget.settings.model_copy(update={"budget_presets": CONSTRAINTS})
    budget = BudgetService(settings, budget.transport, RecordingTelemetry())
    summaries, learner_summary, _ = run_fleet(budget, learner, actors)
    assert learner_summary["transitions_received"] == 2 * STEPS and learner_summary["transitions_rejected"] == 0
    updates = learner_summary["updates_by_schedule"]
    assert updates["base"] > 0 and updates["control"] > 0
    # each device's table was fitted from that device's own samples
    tables = learner_summary["latency_tables"]
    assert set(tables) == {"orin", "nano"} and all(t["samples"] == 64 and t["fits"] == 1 for t in tables.values())
    assert tables["nano"]["fixed_ms"] > 2 * tables["orin"]["fixed_ms"]  # nano is 3x orin

    replay = learner.replay
    decided = ~replay["control_sampled"]
    for actor, summary in zip(actors, summaries, strict=True):
        actor_id = summary["actor_id"]
        assert summary["weight_versions_applied"] >= 3
        series = telemetry[actor_id].series
        assert min(v for _, v in series[f"actor/{actor_id}/components/selection_ms"]) > 0  # the control nodes
        mine = replay["device_id"] == device_index(actor.device.name)
        sampled, fitted = mine & ~decided, mine & decided
        assert 64 <= sampled.sum() <= 160 and fitted.sum() >= 140  # the table arrives some steps after the 64th
        # sampling covered every utilisation; once fitted, deadlines that can be met (with room for
        # the device's jitter: 20% above the cheapest decision) are met ...
        assert {int(n) for n in replay["module_mask"][sampled].sum((1, 2))} >= set(range(8, 13))
        smallest = actor.device.nominal_ms(actor.policy.smallest_units(), actor.policy.units)
        feasible = fitted & (replay["constraint_ms"] >= 1.2 * smallest)
        assert feasible.sum() >= 50 and replay["deadline_miss"][feasible].mean() <= 0.1
        # ... and what runs follows the constraint
        constraint, fraction = replay["constraint_ms"][fitted], replay["executed_fraction"][fitted]
        assert np.corrcoef(constraint, fraction)[0, 1] > 0.4
        low, high = constraint < np.quantile(constraint, 0.25), constraint > np.quantile(constraint, 0.75)
        assert fraction[high].mean() > fraction[low].mean() + 0.1
