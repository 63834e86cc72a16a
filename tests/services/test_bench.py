"""``modec bench`` runs every measurement and writes its figures (a smoke run, not a timing test)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def test_bench_writes_every_figure(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    args = [
        sys.executable,
        "-m",
        "modec_services.cli",
        "bench",
        "--out",
        str(out),
        "--tasks",
        "reach-v3,button-press-v3",
        "--raw-steps",
        "200",
        "--actors",
        "1",
        "--fleet-steps",
        "300",
        "--sac-preset",
        "tiny",
        "--sac-seconds",
        "0.3",
        "--transport-messages",
        "400",
    ]
    result = subprocess.run(args, capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    bench = json.loads((out / "bench.json").read_text())
    assert bench["raw"]["steps_per_s"] > 0
    assert bench["fleet"]["actors"] == 1 and bench["fleet"]["steps_per_s_total"] > 0
    assert bench["fleet"]["transitions_lost"] == 0
    assert bench["fleet_to_raw_per_process"] > 0
    assert bench["transport"]["flat_out"]["received"] == bench["transport"]["flat_out"]["sent"] == 400
    assert bench["transport"]["paced"]["latency_ms"]["p99"] >= bench["transport"]["paced"]["latency_ms"]["p50"] > 0
    assert bench["fleet"]["weight_reach_all_ms"]["versions"] > 0
    for threads in ("threads_1", "threads_2"):
        assert bench["sac"][threads]["updates_per_s"] > 0
    assert "| raw env steps/s" in result.stdout
