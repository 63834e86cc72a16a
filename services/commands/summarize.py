"""``modec summarize``: merge a run folder's per-process parts into summary.json and summary.md."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from modec.errors import ConfigError
from modec.reporting import summary as run_summary
from modec.settings import CommandSettings


class SummarizeSettings(CommandSettings):
    """Merge the per-process parts of a run folder into summary.json and summary.md."""

    model_config = SettingsConfigDict(env_prefix="MODEC_SUMMARIZE_")

    out: Path = Field(description="the run folder (it holds parts/ from each process)")
    run_id: str = Field(default="", description="run id to record; empty means the folder's name")


def run_summarize(s: SummarizeSettings) -> int:
    """For runs started service by service (compose, several hosts): no `modec up` merged them."""
    if not (s.out / "parts").is_dir():
        raise ConfigError(f"{s.out} has no parts/ folder: is it a run folder (--out of the services)?")
    summary = run_summary.collect(s.out, s.run_id or s.out.name)
    run_summary.write(s.out, summary)
    print(run_summary.markdown(summary))
    return 0
