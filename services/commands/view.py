"""``modec view RUN``: open a run's recording in the Rerun viewer, with the modec layout.

Every process of a run writes its own .rrd under ``<run>/rerun/`` and every one of them carries
the same blueprint (modec.reporting.dashboard), so the layout applies whichever file the viewer reads
first; this command only finds the files and starts the viewer that came with the package.
"""

from __future__ import annotations

import shlex
import shutil
import subprocess
import sys
from pathlib import Path

from pydantic import Field
from pydantic_settings import CliPositionalArg, SettingsConfigDict

from modec.errors import ConfigError
from modec.settings import CommandSettings


class ViewSettings(CommandSettings):
    """Open a run's Rerun recording in the native viewer."""

    model_config = SettingsConfigDict(env_prefix="MODEC_VIEW_")

    run: CliPositionalArg[str] = Field(description="run folder, or a run id under runs/")
    renderer: str | None = Field(
        default=None, description="viewer renderer, e.g. vulkan (under Xvfb); none lets the viewer choose"
    )
    print_only: bool = Field(default=False, description="print the viewer command instead of running it")


def run_folder(run: str) -> Path:
    """``run`` as a folder with recordings: the path itself, or ``runs/<run>``."""
    for candidate in (Path(run), Path("runs") / run):
        if (candidate / "rerun").is_dir():
            files = sorted((candidate / "rerun").glob("*.rrd"))
            if files:
                return candidate
            raise ConfigError(f"{candidate / 'rerun'} holds no .rrd file: was the run started with --no-rerun?")
    raise ConfigError(f"{run!r} is neither a run folder nor a run id under runs/ (no rerun/ folder found)")


def viewer_command(s: ViewSettings) -> list[str]:
    folder = run_folder(s.run)
    beside = Path(sys.executable).parent / "rerun"
    viewer = str(beside) if beside.exists() else shutil.which("rerun")
    if viewer is None:
        raise ConfigError("the Rerun viewer (rerun) is not installed beside this Python nor on PATH")
    command = [viewer, *map(str, sorted((folder / "rerun").glob("*.rrd")))]
    if s.renderer:
        command += ["--renderer", s.renderer]
    return command


def run_view(s: ViewSettings) -> int:
    command = viewer_command(s)
    if s.print_only:
        print(shlex.join(command))
        return 0
    return subprocess.run(command, check=False).returncode
