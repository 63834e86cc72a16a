"""DS-Net through the whole system: budget + learner + an Orin and a Nano actor in one pytest process,
over real Zenoh peers and real Meta-World (state observations, the seed's widths)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from test_end_to_end import make_fleet, run_fleet

from modec.policies.dsnet import DSNetConfig
from modec.policies.dsnet.networks import RATIOS
from modec.policies.dsnet.twins import dsnet_units, width_unit

STEPS, SAMPLES = 200, 48
SETTLE = 60  # at most this many steps for the weights with a freshly fitted table to reach the actor
UNITS = dsnet_units(DSNetConfig(), 64, 2, 4)
FRACTION = np.array([UNITS[width_unit(o)].macs for o in range(len(RATIOS))]) / UNITS[width_unit(4)].macs


def test_dsnet_trains_fits_each_devices_widths_and_follows_the_constraint(zenoh_mesh, tmp_path: Path) -> None:
    budget, learner, actors, telemetry = make_fleet(
        zenoh_mesh, tmp_path, steps=STEPS, policy="dsnet", dsnet={"latency_samples": SAMPLES}
    )
    summaries, learner_summary, _ = run_fleet(budget, learner, actors)
    assert learner_summary["transitions_received"] == 2 * STEPS and learner_summary["transitions_rejected"] == 0
    assert learner_summary["updates_by_schedule"]["sac"] > 0 and learner_summary["policy"] == "dsnet"
    # each device's latency table was fitted once, from that device's own samples
    table = learner_summary["latency_table"]
    assert set(table) == {"orin", "nano"} and all(t["samples"] == SAMPLES and t["fits"] == 1 for t in table.values())
    assert table["nano"]["option0_bound_ms"] > 2 * table["orin"]["option0_bound_ms"]  # Nano is 3x Orin
    assert learner_summary["phase"] == "sac"  # no device is sampling any more

    for device, actor_id, summary in zip(["orin", "nano"], ["orin-0", "nano-1"], summaries, strict=True):
        series = telemetry[actor_id].series
        assert summary["weight_versions_applied"] >= 3
        constraint = np.array([v for _, v in series[f"actor/{actor_id}/latency/constraint_ms"]])
        fraction = np.array([v for _, v in series[f"actor/{actor_id}/fraction/executed"]])
        # the width follows the constraint: the largest whose bound in this device's table fits
        bounds = np.array([table[device][f"option{o}_bound_ms"] for o in range(len(RATIOS))])
        fits = bounds[None, :] <= constraint[:, None]
        expected = FRACTION[np.where(fits.any(1), (fits * np.arange(len(RATIOS))).max(1), 0)]
        assert expected.max() < 0.1  # at 12 ms on Orin and 36 ms on Nano only 0.125 and 0.25 fit
        # every decision from shortly after the fit on (the weights take a moment to arrive; a few
        # sampling draws just before may match by chance)
        wrong = np.nonzero(~np.isclose(fraction, expected, rtol=1e-5))[0]
        arrived = int(wrong.max()) + 1
        assert arrived <= table[device]["rows"] + SETTLE, (arrived, table[device]["rows"])
        late = slice(arrived, STEPS)
        assert len(fraction[late]) >= 50
        assert len(np.unique(fraction[late])) == 2  # both 0.125 and 0.25 ran: the constraint straddles a bound
        assert np.corrcoef(constraint[late], fraction[late])[0, 1] > 0.5
        # and deadlines are met (the bounds keep 97% of each width's samples)
        misses = {int(t["env_step"]) for t, _ in series[f"actor/{actor_id}/latency/deadline_miss"]}
        assert sum(step in misses for step in range(arrived, STEPS)) <= 0.08 * (STEPS - arrived)
