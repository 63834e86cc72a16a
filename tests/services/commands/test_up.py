"""``modec up`` as a user runs it: separate OS processes, Zenoh peers on loopback, files out."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import wait_until

MODEC = [sys.executable, "-m", "services.cli"]
SMALL = [
    "--learning",
    "sac",  # the fleet's mechanics under the seed's protocol (modec up's default is dagger)
    "--tasks",
    "reach-v3,button-press-v3",
    "--sac-preset",
    "tiny",
    "--sac.batch-size",
    "16",
    "--actor.transition-batch",
    "16",
]


def processes_of(run: Path) -> list[int]:
    """Live processes whose command line names the run folder ``run`` (modec up's and each child's
    ``--out``): this test's own, not another run with the same id elsewhere on the machine."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmdline = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if str(run).encode() in cmdline and int(entry.name) != os.getpid():
                pids.append(int(entry.name))
    # the services forked by the fork server carry its command line: look for the pids up recorded
    summary = run / "summary.json"
    if summary.exists():
        for entry in json.loads(summary.read_text()).get("exit_codes_by_process", []):
            status = Path(f"/proc/{entry['pid']}/stat")
            try:
                state = status.read_text().rsplit(")", 1)[1].split()[0]
            except (OSError, IndexError):
                continue  # gone
            if state != "Z" and entry["pid"] not in pids:  # a zombie has exited (its parent reaps it)
                pids.append(int(entry["pid"]))
    return pids


BLUEPRINT_BOOKKEEPING = {"rerun.controls.RowId", "blueprint", "log_time"}
UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def recorded(folder: Path) -> tuple[dict[str, set[str]], list[str]]:
    """Entity paths with data (not only static styling) -> their timelines; each file's blueprint."""
    from rerun.chunk import RrdReader

    entities: dict[str, set[str]] = {}
    blueprints = []
    for path in sorted(folder.glob("*.rrd")):
        reader = RrdReader(path)
        for chunk in reader.stream(store=reader.recordings()[0]).to_chunks():
            if not chunk.is_static and chunk.num_rows > 0:
                entities.setdefault(str(chunk.entity_path).lstrip("/"), set()).update(chunk.timeline_names)
        (store,) = reader.blueprints()
        rows = []
        for chunk in reader.stream(store=store).to_chunks():
            batch = chunk.to_record_batch()
            values = {n: batch.column(n).to_pylist() for n in batch.schema.names if n not in BLUEPRINT_BOOKKEEPING}
            rows.append(UUID.sub("<id>", f"{chunk.entity_path} {values}"))  # ids differ per process
        blueprints.append("\n".join(sorted(rows)))
    return entities, blueprints


EVENTS = ("/deadline_miss", "/apply_delay_ms")  # series logged only when a miss or a pushed version happens


def check_dashboard(folder: Path, actor_ids: list[str]) -> None:
    """Every view's entities exist, on the shared wall-clock timeline, and every file carries the same
    blueprint (so the layout applies however the files are opened)."""
    from modec.policies import get_builder
    from modec.policies.sac import learning_figures
    from modec.reporting.dashboard import WALL_TIME, layout

    entities, blueprints = recorded(folder)
    tabs = layout(actor_ids, learning_figures(get_builder("static").figures, "sac"))
    assert [t.name for t in tabs] == [*actor_ids, "learner", "weights", "budget"]
    for tab in tabs:
        for plot in tab.plots:
            for pattern in plot.contents:
                if pattern.endswith(EVENTS):
                    continue  # logged when it happens: a short run may have none (checked per plot below)
                assert "*" not in pattern.removesuffix("/**"), f"the viewer cannot match {pattern}"
                prefix = pattern.removesuffix("/**")
                matches = [e for e in entities if e == prefix or (pattern.endswith("/**") and e.startswith(prefix))]
                assert matches, f"{tab.name} / {plot.title}: nothing logged at {pattern}"
                assert all(WALL_TIME in entities[e] for e in matches), f"{pattern} is not on {WALL_TIME}"
            assert any(e.startswith(p.removesuffix("/**")) for p in plot.contents for e in entities), plot.title
    assert len(blueprints) == 6 and len(set(blueprints)) == 1, "the files carry different blueprints"


def test_up_runs_to_completion_and_writes_the_run_folder(tmp_path: Path) -> None:
    out = tmp_path / "run"
    result = subprocess.run(
        [
            *MODEC,
            "up",
            "--steps",
            "150",
            "--actor.max-episode-steps",
            "50",
            "--eval.every",
            "100",
            "--eval.episodes",
            "1",
            "--devices",
            "orin,host",
            "--run-id",
            "up-test",
            "--out",
            str(out),
            *SMALL,
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "found in sys.modules" not in result.stderr, result.stderr  # no runpy warning per forked service
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run_id"] == "up-test"
    assert summary["status"] == "finished"
    assert [a["actor_id"] for a in summary["actors"]] == ["host-0", "orin-0"]
    for actor in summary["actors"]:
        assert actor["env_steps"] == 150
        assert actor["transitions_sent"] == 150
        assert set(actor["latency_ms"]) == {"p50", "p95", "p99"}
        assert actor["weight_versions_applied"] >= 1
        for key in ("device", "deadline_misses", "episodes", "success_rate"):
            assert key in actor
    host = next(a for a in summary["actors"] if a["device"] == "host")
    assert 0 < host["latency_ms"]["p50"] < 50  # real wall time of a small network on this CPU
    learner = summary["learner"]
    assert learner["transitions_received"] == 300
    assert learner["transitions_rejected"] == 0
    assert learner["weight_versions_published"] >= 2
    assert set(learner["policy_lag"]) == {"mean", "max"}
    assert summary["budget"]["samples_sent"] >= 300
    assert summary["transitions_lost"] == 0
    # start-up per process: the phases in the order they happen, ending at the first step or at serving
    startup = summary["startup_s"]
    assert set(startup) == {"budget", "learner", "evaluator", "host-0", "orin-0"}
    for name, entry in startup.items():
        phases = entry["phases_s"]
        last = "serving" if name in ("budget", "learner", "evaluator") else "first_step"
        assert list(phases)[0] == "imported" and list(phases)[-1] == last, (name, phases)
        assert list(phases.values()) == sorted(phases.values()) and entry["ready_s"] == phases[last]
    # evaluation during training: versions evaluated on held-out goals, the best kept beside the last
    curve = learner["eval"]["curve"]
    assert curve and all(p["episodes"] == 1 for p in curve) and learner["eval"]["best"] in curve
    assert (out / "learner" / "best" / "checkpoint.json").exists()
    # the learner trains with the preset and the settings laid over it
    assert learner["sac"]["batch_size"] == 16 and learner["sac"]["replay_ratio"] == 0.5  # tiny's ratio
    assert learner["schedules"]["sac"]["batch_size"] == 16
    settings = json.loads((out / "settings.json").read_text())
    assert settings["command"] == "up" and settings["settings"]["steps"] == 150
    assert settings["sources"]["steps"] == "cli" and settings["sources"]["sac.batch_size"] == "cli"
    assert settings["sources"]["sac.replay_ratio"] == "preset:tiny"
    assert settings["sources"]["seed"] == "default"
    assert settings["processes"]["orin-0"]["actor_id"] == "orin-0"
    assert settings["processes"]["orin-0"]["transition_batch"] == 16
    assert settings["processes"]["learner"]["sac"]["batch_size"] == 16
    assert "| orin-0 | orin | 150 |" in (out / "summary.md").read_text()
    assert "| orin-0 | orin | 150 |" in result.stdout  # the summary table is printed too
    rrds = sorted(p.name for p in (out / "rerun").glob("*.rrd"))
    assert rrds == [
        "actor-host-0.rrd",
        "actor-orin-0.rrd",
        "budget-main.rrd",
        "evaluator-main.rrd",
        "learner-main.rrd",
        "up-main.rrd",
    ]
    rerun = Path(sys.executable).parent / "rerun"
    verify = subprocess.run(
        [str(rerun), "rrd", "verify", *map(str, (out / "rerun").glob("*.rrd"))],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert verify.returncode == 0, verify.stderr
    check_dashboard(out / "rerun", ["host-0", "orin-0"])
    assert processes_of(out) == []  # every child reaped

    # `modec summarize` rebuilds the same summary from the parts (for runs started service by service)
    (out / "summary.json").unlink()
    merged = subprocess.run(
        [*MODEC, "summarize", "--out", str(out), "--run-id", "up-test"], capture_output=True, text=True, timeout=120
    )
    assert merged.returncode == 0, merged.stderr
    rebuilt = json.loads((out / "summary.json").read_text())
    assert rebuilt["actors"] == summary["actors"] and rebuilt["learner"] == summary["learner"]

    # the same folder again: refused without --resume; with it, the learner resumes
    again = [*MODEC, "up", "--steps", "50", "--devices", "orin", "--run-id", "up-test", "--out", str(out), *SMALL]
    refused = subprocess.run(again, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "already holds a run" in refused.stderr
    resumed = subprocess.run([*again, "--resume"], capture_output=True, text=True, timeout=900)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["learner"]["resumed_from_updates"] == learner["updates"]
    assert summary["learner"]["transitions_received"] == 350
    assert summary["learner"]["transitions_received_session"] == 50
    assert summary["transitions_lost"] == 0
    assert [a["actor_id"] for a in summary["actors"]] == ["orin-0"]
    # the first session's outputs were kept aside, not mixed in
    first = json.loads((out / "sessions" / "0" / "summary.json").read_text())
    assert first["learner"]["transitions_received"] == 300
    assert (out / "sessions" / "0" / "logs" / "learner.log").exists()


def test_up_stops_cleanly_on_sigterm(tmp_path: Path) -> None:
    out = tmp_path / "run"
    process = subprocess.Popen(
        [
            *MODEC,
            "up",
            "--steps",
            "1000000",
            "--devices",
            "orin",
            "--run-id",
            "up-sigterm",
            "--out",
            str(out),
            *SMALL,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        # wait until the learner has received transitions, i.e. the whole system is running
        log = out / "logs" / "learner.log"
        assert wait_until(lambda: processes_of(out) and log.exists(), timeout=60)
        # the actor is stepping once it has sent transitions
        actor_log = out / "logs" / "orin-0.log"
        assert wait_until(lambda: actor_log.exists() and "sent its first" in actor_log.read_text(), timeout=120)
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert summary["exit_codes"] == {"budget": 0, "learner": 0, "orin-0": 0, "evaluator": 0}
    actor = summary["actors"][0]
    assert 0 < actor["env_steps"] < 1000000
    # what the actor sent before stopping reached the learner
    assert summary["learner"]["transitions_received"] == actor["transitions_sent"]
    time.sleep(0)  # nothing left running
    assert processes_of(out) == []


def test_the_default_run_learns_from_the_experts_on_normalised_inputs(tmp_path: Path) -> None:
    """modec up's defaults are DAgger with normalised inputs and training episodes cut at their first
    success: the expert acts on a decaying share of steps, every row is labelled, the acting network
    regresses on the labels, and episodes end at success."""
    out = tmp_path / "run"
    steps = 400
    result = subprocess.run(
        [
            *MODEC,
            "up",
            "--steps",
            str(steps),
            "--devices",
            "orin",
            "--tasks",
            "reach-v3,button-press-v3",
            "--imitation.learning-starts",
            "100",
            "--imitation.beta-decay-steps",
            "200",
            "--eval.every",
            "0",
            "--no-rerun",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    settings = json.loads((out / "settings.json").read_text())
    assert settings["sources"]["learning"] == "default" and settings["settings"]["learning"] == "dagger"
    assert settings["settings"]["obs_norm"] is True and settings["settings"]["cut_after_success"] == 0
    assert settings["processes"]["orin-0"]["cut_after_success"] == 0
    assert settings["processes"]["learner"]["learning"] == "dagger"
    summary = json.loads((out / "summary.json").read_text())
    (actor,) = summary["actors"]
    assert actor["learning"] == "dagger"
    # beta falls from 1 to 0 over the first 200 steps: the expert executed about half of those, none after
    assert 50 < actor["expert_steps"] < 200
    # the expert reaches its goals within 26 to 79 steps: cut there, episodes end long before their
    # 500 steps (uncut, a 400-step run would end none)
    assert actor["episodes"] >= 2
    learner = summary["learner"]
    assert learner["schedules"]["sac"]["batch_size"] == 128  # --imitation.batch-size: the regression's
    assert learner["updates"] >= 0.25 * (steps - 100) * 0.9  # --imitation.ratio 0.25 once 100 rows are in
