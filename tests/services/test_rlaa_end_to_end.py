"""rlaa through the real fleet: budget, learner and two actors over Zenoh peers, real Meta-World."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_end_to_end import make_fleet, run_fleet

from modec.emulation.devices import device_index

STEPS, SAMPLES = 300, 80


def test_rlaa_trains_end_to_end_and_its_depth_follows_the_constraint(zenoh_mesh, tmp_path: Path) -> None:
    rlaa = {"latency_samples": SAMPLES, "high_batch": 32, "high_lr": 1e-3, "high_ratio": 0.1}
    budget, learner, actors, telemetry = make_fleet(zenoh_mesh, tmp_path, steps=STEPS, policy="rlaa", rlaa=rlaa)
    summaries, learner_summary, _ = run_fleet(budget, learner, actors)
    assert learner_summary["transitions_received"] == 2 * STEPS and learner_summary["transitions_rejected"] == 0
    assert sum(s["transitions_sent"] for s in summaries) == 2 * STEPS
    updates = learner_summary["updates_by_schedule"]
    assert updates["low"] > 0 and updates["high"] > 0
    # each device's latency table was fitted from that device's own samples
    tables = learner_summary["latency_tables"]
    assert set(tables) == {"orin", "nano"} and all(t["samples"] == SAMPLES and t["fits"] == 1 for t in tables.values())
    replay = learner.replay
    for actor, summary in zip(actors, summaries, strict=True):
        actor_id, device = summary["actor_id"], actor.device.name
        table = tables[device]
        assert min(v for _, v in telemetry[actor_id].series[f"actor/{actor_id}/components/selection_ms"]) > 0
        mine = replay["device_id"] == device_index(device)
        sampled, fitted = mine & replay["depth_sampled"], mine & ~replay["depth_sampled"]
        # the table arrives with the weights some steps after the device's SAMPLES-th row
        assert SAMPLES <= sampled.sum() <= SAMPLES + 120 and fitted.sum() >= 100
        assert set(replay["depth_option"][sampled]) == {0, 1, 2, 3}  # sampling covered every depth
        # once the table is fitted, deadlines are met...
        assert replay["deadline_miss"][fitted].mean() <= 0.1, summary["deadline_miss_rate"]
        # ...and the depth follows the constraint: only depth 1 fits below depth 2's bound, deeper ones above
        constraint, depth = replay["constraint_ms"][fitted], replay["depth_option"][fitted]
        fraction = replay["executed_fraction"][fitted]
        tight, loose = constraint < table["option1_bound_ms"], constraint >= table["option3_bound_ms"]
        assert tight.any() and loose.any(), (table, np.sort(constraint))
        assert set(depth[tight]) == {0} and fraction[tight].max() < 0.2  # depth 1: 13% of the full low level's MACs
        assert fraction[loose].mean() > fraction[tight].max() + 0.1 and len(set(depth[loose])) > 1
        assert summary["weight_versions_applied"] >= 3
