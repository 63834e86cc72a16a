"""Import path = file path, and the wheel the Dockerfile builds holds every module of the tree."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_import_paths_name_their_files() -> None:
    import modec.emulation.devices
    import services.actor.service
    import services.cli

    assert Path(modec.emulation.devices.__file__) == ROOT / "shared" / "modec" / "emulation" / "devices.py"
    assert Path(services.actor.service.__file__) == ROOT / "services" / "actor" / "service.py"
    assert Path(services.cli.__file__) == ROOT / "services" / "cli.py"


def test_wheel_holds_every_module(tmp_path: Path) -> None:
    # what the Dockerfile copies, built from a clean copy (no stale build/ folder can help)
    source = tmp_path / "src"
    for name in ("pyproject.toml", "README.md"):
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, source / name)
    for name in ("shared", "services"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
        + ["-w", str(tmp_path), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = tmp_path.glob("modec-*.whl")
    in_wheel = {name for name in zipfile.ZipFile(wheel).namelist() if name.endswith(".py")}
    in_tree = {
        str(path.relative_to(base))
        for base, package in ((ROOT / "shared", "modec"), (ROOT, "services"))
        for path in (base / package).rglob("*.py")
    }
    assert in_tree, "no modules found in the tree"
    assert in_tree == in_wheel, f"tree only: {sorted(in_tree - in_wheel)}; wheel only: {sorted(in_wheel - in_tree)}"
