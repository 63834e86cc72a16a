"""``modec bench`` runs every measurement and writes its figures (a smoke run, not a timing test)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


def test_bench_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    args = [
        sys.executable,
        "-m",
        "services.cli",
        "bench",
        "--out",
        str(out),
        "--tasks",
        "reach-v3,button-press-v3",
        "--raw-steps",
        "200",
        "--rounds",
        "1",
        "--devices",
        "orin",
        "--fleet-steps",
        "600",  # long enough that a pushed weight version reaches the actor on a busy machine
        "--sac-preset",
        "tiny",
        "--sac-seconds",
        "0.3",
        "--sac-batches",
        "32",
        "--transport-messages",
        "400",
    ]
    result = subprocess.run(args, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    bench = json.loads((out / "bench.json").read_text())
    raw, fleet, sac = bench["raw"], bench["fleet"], bench["sac"]
    assert raw["steps_per_s"] > 0 and raw["metaworld_steps_per_s"] > 0
    assert raw["to_metaworld"] == round(raw["steps_per_s"] / raw["metaworld_steps_per_s"], 3)
    # isolated costs bracket the fleet: --rounds 1 before it, one after, the fastest kept
    assert len(raw["rounds"]["steps_per_s"]) == 2 and raw["steps_per_s"] == max(raw["rounds"]["steps_per_s"])
    assert len(sac["policy"]["rounds"]["threads_1"]) == 2
    assert fleet["actors"] == 1 and fleet["steps_per_s"] > 0
    assert fleet["transitions_lost"] == 0
    assert fleet["bound"]["steps_per_s"] >= fleet["bound"]["serial_learner_steps_per_s"] > 0
    assert fleet["to_bound"] == round(fleet["steps_per_s"] / fleet["bound"]["steps_per_s"], 3)
    assert fleet["transport_latency_ms"]["p99"] >= fleet["transport_latency_ms"]["p50"] > 0
    # collect-to-replay includes the batching wait, so it is never below publish-to-receive
    assert fleet["collect_to_replay_ms"]["p50"] >= fleet["transport_latency_ms"]["p50"]
    assert bench["transport"]["flat_out"]["received"] == bench["transport"]["flat_out"]["sent"] == 400
    assert bench["transport"]["paced"]["latency_ms"]["p99"] >= bench["transport"]["paced"]["latency_ms"]["p50"] > 0
    assert fleet["weight_reach_all_ms"]["versions"] > 0
    for threads in ("threads_1", "threads_2"):
        assert sac["updates_per_s"]["batch_32"][threads] > 0
        assert sac["policy"]["updates_per_s"][threads] > 0
    assert "to_sb3" not in sac  # no --sb3-python: not measured, and said so
    goals = bench["goals"]
    assert goals["sac.to_sb3.min"]["met"] is None and goals["raw.to_metaworld"]["met"] in (True, False)
    assert set(goals) >= {"fleet.to_bound", "fleet.transport_latency_ms.p99", "fleet.weight_reach_all_ms.p99"}
    assert "| raw env steps/s" in result.stdout and "| fleet.to_bound |" in result.stdout


def test_weight_reach_counts_a_skipped_version_when_a_newer_one_lands() -> None:
    from services.bench.command import weight_reach_ms

    published = {"0": 0.0, "1": 10.0, "2": 10.5, "3": 20.0}
    applied = [{"1": 10.1, "3": 20.2}, {"2": 10.6}]  # actor 0 skipped 2, actor 1 skipped 1 and never got 3
    reach = weight_reach_ms(published, applied)
    # v1: actor 0 at 10.1, actor 1 (via v2) at 10.6 -> 600 ms; v2: 20.2 vs 10.6 -> 9700 ms; v3: unreached
    assert reach == pytest.approx([600.0, 9700.0])


def test_the_load_reaches_a_live_learner_and_nothing_is_lost(tmp_path: Path) -> None:
    """``modec bench --load``'s second half, at a small rate: what the streams send, the learner
    holds; streams that keep to the credits are held back by them (without credits, the same path
    is the chaos tests' and modec fuzz's)."""
    from services.bench.load import load_run

    load = load_run(
        tmp_path, rate=3000.0, seconds=6.0, streams=4, tasks="reach-v3", offline_steps=2000, flow_control=True
    )
    assert load["sent"] > 0 and load["accepted"] == load["sent"] and load["lost"] == 0
    assert load["duplicates_stored"] == 0 and load["unacknowledged_at_end"] == 0
    assert load["peak_rss_mb"]["learner"] > 0
    assert load["back_pressure"]["streams_held_by_credits_batches"] > 0  # no learner trains at 3000/s here
