"""``modec fuzz``: hostile payloads against the running services, over real Zenoh on loopback.

The budget service, the learner (tiny SAC preset), one actor and the evaluator run in this process,
each on its own Zenoh peer; a fifth peer sends ``--cases`` hostile payloads (:mod:`modec.wire.fuzz`)
spread over every key a service listens to, one key after the other. ``modec up``'s progress line
and an actor's budget client are fuzzed too (the harness runs them as ``up`` and the actor do).
For each receiver it reports what was sent, what the receiver counted as dropped, the log lines
that named a drop, and what it kept anyway; then it checks every service still serves (a valid
batch taken, a weights query and a budget query answered, stats taken, an evaluation run, weights,
credits and a budget reply taken). The report goes to ``--out``/fuzz.json and to the terminal;
the exit code is 1 if any check fails.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import shutil
import time
from pathlib import Path

from modec.errors import ConfigError
from services.commands.fuzz_harness import DropLines, Harness
from services.commands.fuzz_settings import FuzzSettings

# ---------------------------------------------------------------------------- the command


def run_fuzz(s: FuzzSettings) -> int:
    if s.out.exists() and not s.out.is_dir():
        raise ConfigError(f"--out {s.out} is a file; give a folder")
    shutil.rmtree(s.out / "run", ignore_errors=True)  # the services' scratch run, made anew each time
    s.out.mkdir(parents=True, exist_ok=True)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    lines = _log_to(s.out / "fuzz.log")
    started = time.monotonic()
    try:
        with Harness(s, lines, run_id=f"fuzz-{os.getpid()}-{secrets.token_hex(2)}") as harness:
            report = harness.run()
            stopping = time.monotonic()
        report["seconds"]["stop"] = round(time.monotonic() - stopping, 2)
    finally:
        for handler in list(root.handlers):
            root.removeHandler(handler)
            handler.close()
        for handler in handlers:
            root.addHandler(handler)
        root.setLevel(level)
    report["wall_s"] = round(time.monotonic() - started, 1)
    (s.out / "fuzz.json").write_text(json.dumps(report, indent=2))
    print(table(report))
    print(f"written: {s.out / 'fuzz.json'} (log: {s.out / 'fuzz.log'})")
    return 0 if report["ok"] else 1


def _log_to(path: Path) -> DropLines:
    """Every service's log to ``path`` (thousands of drop warnings: not for the terminal)."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    file_handler = logging.FileHandler(path, mode="w")
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(threadName)s %(name)s: %(message)s"))
    lines = DropLines()
    root.addHandler(file_handler)
    root.addHandler(lines)
    root.setLevel(logging.INFO)
    return lines


def table(report: dict) -> str:
    head = ("service", "key", "via", "model", "sent", "counted", "logged", "kept", "serving", "ok")
    rows = [head, tuple("---" for _ in head)]
    for r in report["receivers"]:
        counted = f"answered {r['answered']}" if "answered" in r else r["counted"]
        key = r["key"].split("/", 2)[-1]  # without modec/<run_id>/
        row = (
            r["service"],
            key,
            r["via"],
            r["model"],
            r["sent"],
            counted,
            r["logged"],
            r["kept"],
            r["serving"],
            r["ok"],
        )
        rows.append(row)
    widths = [max(len(str(row[i])) for row in rows) for i in range(len(head))]
    lines = ["| " + " | ".join(f"{str(v):<{w}}" for v, w in zip(row, widths, strict=True)) + " |" for row in rows]
    verdict = "every check passed" if report["ok"] else "FAILED:\n  " + "\n  ".join(report["failures"])
    errors = [f"{name} stopped: {error}" for name, error in report["service_errors"].items()]
    return "\n".join([*lines, "", f"{report['cases']} cases in {report['wall_s']} s: {verdict}", *errors])
