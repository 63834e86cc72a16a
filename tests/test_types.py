"""The library type-checks: ``mypy`` (configured in pyproject.toml, ``[tool.mypy]``: ``shared/modec``
with the pydantic plugin) reports no error. Its cache (``.mypy_cache/`` at the repository root)
makes a rerun take seconds; a fresh clone pays the whole check once (about 35 s of CPU)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_library_type_checks() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "mypy"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-8000:] + done.stderr[-2000:]
