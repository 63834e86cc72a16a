"""``modec fuzz``: hostile payloads to the running services over Zenoh, a report per receiver."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import main

CASES = 300
RECEIVERS = [  # (service, key, via): every one counts, logs and drops every hostile payload
    ("learner", "actor/fuzz-0/transitions", "put"),
    ("learner", "evaluator/report", "put"),
    ("learner", "learner/weights", "query"),
    ("budget", "budget/fuzz-0", "query"),
    ("learner", "actor/fuzz-0/stats", "put"),
    ("up", "actor/fuzz-0/stats", "put"),
    ("up", "learner/stats", "put"),
    ("actor", "learner/credits/orin-0", "put"),
    ("actor", "budget/orin-0", "reply"),
    ("actor", "learner/weights", "put"),
    ("evaluator", "learner/eval_request", "put"),
]


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path_factory.mktemp("fuzz")
    # --quiet-s: how long a receiver may take nothing before its remaining payloads count as dropped
    # uncounted (and the last evaluation as not run): a healthy receiver takes them all and is never
    # waited for that long; a busy machine stalls one for a second, and took 12 s for that evaluation
    args = [sys.executable, "-m", "services.cli", "fuzz", "--cases", str(CASES), "--out", str(out), "--quiet-s", "60"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=900)
    assert (out / "fuzz.json").exists(), result.stdout[-3000:] + result.stderr[-3000:]
    return result, json.loads((out / "fuzz.json").read_text())


def rows(report: dict) -> dict[tuple[str, str, str], dict]:
    return {(r["service"], r["key"].split("/", 2)[-1], r["via"]): r for r in report["receivers"]}


def test_every_key_every_service_listens_to_gets_hostile_payloads(fuzz) -> None:
    result, report = fuzz
    by_key = rows(report)
    assert set(by_key) == set(RECEIVERS)
    assert report["cases"] == CASES
    once = [r for r in report["receivers"] if r["service"] != "up" or r["key"].endswith("learner/stats")]
    assert sum(r["sent"] for r in once) == CASES  # actor stats go to the learner and to up's progress line
    for row in report["receivers"]:
        assert row["sent"] >= CASES // 10 and sum(row["families"].values()) == row["sent"]
    transitions = by_key["learner", "actor/fuzz-0/transitions", "put"]
    assert {"truncated", "huge_length", "deep_nesting", "array", "non_finite", "actor_id", "replay"} <= set(
        transitions["families"]
    )
    assert "| learner" in result.stdout and "fuzz.json" in result.stdout


def test_healthy_receivers_count_log_and_drop_everything_and_still_serve(fuzz) -> None:
    _, report = fuzz
    by_key = rows(report)
    for key in RECEIVERS:
        row = by_key[key]
        assert row["ok"], (key, row["why"])
        assert row["kept"] == 0 and row["serving"]
    checks = report["serving_checks"]
    for check in (
        "learner: a valid batch is taken",
        "learner: a weights query is answered",
        "learner: valid stats are taken",
        "learner: a valid report is taken",
        "budget: a valid query is answered",
        "up: valid stats are taken",
        "actor: a valid budget reply is taken",
    ):
        assert checks[check], check


def test_every_receiver_passes(fuzz) -> None:
    result, report = fuzz
    assert result.returncode == 0 and report["ok"], report["failures"]


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--cases", "0"], "cases"),
        (["--families", "bogus"], "families"),
        (["--settle-s", "-1"], "settle_s"),
        (["--host", "localhost:7447"], "host"),
    ],
)
def test_bad_settings_stop_the_start_naming_the_value(args: list[str], named: str, capsys) -> None:
    assert main(["fuzz", *args]) == 2
    err = capsys.readouterr().err
    assert named in err


def test_a_bad_config_file_names_the_value(tmp_path: Path, capsys) -> None:
    config = tmp_path / "fuzz.toml"
    config.write_text("cases = -5\n")
    assert main(["fuzz", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "cases" in err and str(config) in err
