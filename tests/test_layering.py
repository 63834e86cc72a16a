"""The layering of the code (pyproject.toml, ``[tool.importlinter]``) holds: ``lint-imports`` keeps
every contract (the library never imports the services, its folders are layers, ``sac`` is a pure
algorithm, emulation knows no policy, the services do not import each other)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_import_contract_is_kept() -> None:
    done = subprocess.run(
        [sys.executable, "-c", "from importlinter.cli import lint_imports_command; lint_imports_command()"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-2000:]
    assert "BROKEN" not in done.stdout and done.stdout.count("KEPT") == 5, done.stdout
