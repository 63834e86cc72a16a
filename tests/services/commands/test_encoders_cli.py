"""``modec frames``, ``modec encoders train NAME`` and ``modec encoders report`` as a user runs them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

MODEC = [sys.executable, "-m", "services.cli"]


def modec(*args: str) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([*MODEC, *args], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    return result


def test_mine_train_and_report_from_the_command_line(tmp_path: Path) -> None:
    frames, encoders = tmp_path / "frames", tmp_path / "encoders"
    mined = modec(
        "frames",
        "--out",
        str(frames),
        "--frames",
        "160",
        "--image-size",
        "16",
        "--tasks",
        "reach,button-press",
        "--episode-steps",
        "40",
        "--every",
        "2",
        "--workers",
        "1",
    )
    assert "160 frames" in mined.stdout
    manifest = json.loads((frames / "manifest.json").read_text())
    assert manifest["plan"]["tasks"] == ["reach-v3", "button-press-v3"] and manifest["image_size"] == 16
    trained = modec(
        "encoders",
        "train",
        "vae",
        "--frames",
        str(frames),
        "--out",
        str(encoders),
        "--encoder.image-size",
        "16",
        "--encoder.batch-size",
        "16",
        "--encoder.epochs",
        "3",
        "--max-steps",
        "10",  # stops within the second epoch, which is validated and saved as it stands
    )
    assert "vae: 2 epochs" in trained.stdout
    for suffix in (".safetensors", ".json", ".rrd"):
        assert (encoders / f"vae{suffix}").stat().st_size > 0
    written = json.loads((encoders / "vae.json").read_text())
    assert written["stopped_early"] and written["history"][-1]["step"] == 10
    settings = written["config"]
    assert settings["image_size"] == 16 and settings["epochs"] == 3 and settings["latent_size"] == 64
    report = modec("encoders", "report", "--encoders", str(encoders), "--frames", str(frames))
    assert "| vae |" in report.stdout
    assert (encoders / "report" / "report.md").is_file() and (encoders / "report" / "recon-vae.png").is_file()
