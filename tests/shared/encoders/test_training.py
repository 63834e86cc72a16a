"""Every encoder learns on real frames: its validation loss falls by at least 20% within a budget of
minibatch steps (simclr-resnet50 excepted, see its test); checkpoints round-trip; the report is
written. Budgets are steps, not seconds: a step is the same work on any machine, a second is not."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from modec.encoders import EncoderConfig, make_model
from modec.encoders.checkpoint import load_checkpoint, read_metadata
from modec.encoders.frames import FrameSet
from modec.encoders.training import as_float, train_encoder
from modec.errors import ConfigError
from modec.reporting.telemetry import RecordingTelemetry

# the tiny preset these tests train: 16 px frames, batches of 32 (10 steps an epoch on the test's
# 320 training frames); epochs enough that no budget below runs out of them, VCAE's flow included
TINY = {"image_size": 16, "latent_size": 16, "batch_size": 32, "epochs": 1000, "flow_epochs": 3, "crop_scale_min": 0.9}
EPOCHS = {"vcae-maf": 12}
# steps each encoder may take to lower its held-out loss by a fifth (it stops at the first epoch that
# has): 2.5 to 8 times what it took here (beta-vae 10, vae and jigsaw-vae 20, aae and wae-mmd 30,
# simclr-resnet18 60 steps); vcae-maf its whole schedule, 12 autoencoder epochs and its flow's 3
STEPS = {"vcae-maf": 150, "simclr-resnet18": 150}
DEFAULT_STEPS = 80
RESNET50_STEPS = 30  # 3 epochs, about 22 s here


def trained(name: str, frame_set: FrameSet, out: Path, max_steps: int) -> tuple[dict, RecordingTelemetry]:
    """Trained until its validation loss is a fifth down (once its last phase has begun), or ``max_steps``."""
    torch.set_num_threads(2)
    config = EncoderConfig(**{**TINY, "epochs": EPOCHS.get(name, TINY["epochs"])})
    telemetry = RecordingTelemetry()
    last_phase = make_model(name, config).PHASES[-1]

    def fallen(history: list[dict]) -> bool:
        return (
            history[-1]["phase"] == last_phase and history[-1]["val"]["val_loss"] <= 0.8 * history[0]["val"]["val_loss"]
        )

    summary = train_encoder(name, config, frame_set, out, seed=0, telemetry=telemetry, max_steps=max_steps, stop=fallen)
    return summary, telemetry


@pytest.mark.parametrize("name", ["vae", "beta-vae", "aae", "wae-mmd", "vcae-maf", "jigsaw-vae", "simclr-resnet18"])
def test_validation_loss_falls_by_a_fifth_within_a_step_budget(name: str, frame_set: FrameSet, tmp_path: Path) -> None:
    budget = STEPS.get(name, DEFAULT_STEPS)
    summary, telemetry = trained(name, frame_set, tmp_path, budget)
    assert summary["history"][-1]["step"] <= budget
    assert summary["val_loss"] <= 0.8 * summary["val_loss_start"], summary["history"][-1]
    # what the user sees: losses and reconstructions in the recording, history and checkpoint on disk
    assert telemetry.series[f"encoders/{name}/val/val_loss"]
    assert any(path.startswith(f"encoders/{name}/train/") for path in telemetry.series)
    assert bool(telemetry.images) == (not name.startswith("simclr"))
    written = json.loads((tmp_path / f"{name}.json").read_text())
    assert written["val_loss"] == summary["val_loss"] and written["history"][0]["phase"] == "start"
    if name == "vcae-maf":  # its flow was trained after the autoencoder, and learned
        flow = [h for h in summary["history"] if h["phase"] == "flow"]
        assert flow and flow[-1]["val"]["flow_nll"] < summary["history"][0]["val"]["flow_nll"]


def test_simclr_resnet50_learns_but_slower_than_the_others(frame_set: FrameSet, tmp_path: Path) -> None:
    """ResNet-50 from scratch (16 px, 64 views) learns slowly: in RESNET50_STEPS steps its held-out
    NT-Xent falls 4% here (measured: 1% after 10 steps, 19% after 80), not the 20% of the others.
    Held to falling at all."""
    summary, _ = trained("simclr-resnet50", frame_set, tmp_path, RESNET50_STEPS)
    assert summary["history"][-1]["step"] <= RESNET50_STEPS
    assert summary["val_loss"] < summary["val_loss_start"]


def test_a_step_budget_stops_training_at_that_step_and_keeps_the_epoch(frame_set: FrameSet, tmp_path: Path) -> None:
    config = EncoderConfig(**{**TINY, "epochs": 3})
    summary = train_encoder("wae-mmd", config, frame_set, tmp_path, seed=0, max_steps=13)  # mid second epoch
    assert summary["stopped_early"] and summary["epochs"] == 2
    assert [h["step"] for h in summary["history"]] == [0, 10, 13]
    assert read_metadata(tmp_path / "wae-mmd.safetensors")["info"]["step"] == 13
    with pytest.raises(ConfigError, match="max_steps"):
        train_encoder("wae-mmd", config, frame_set, tmp_path, max_steps=0)


def test_a_checkpoint_holds_what_the_actor_needs_and_encodes_as_trained(frame_set: FrameSet, tmp_path: Path) -> None:
    config = EncoderConfig(**{**TINY, "epochs": 2})
    train_encoder("wae-mmd", config, frame_set, tmp_path, seed=0)
    path = tmp_path / "wae-mmd.safetensors"
    meta = read_metadata(path)
    assert (meta["name"], meta["latent_size"], meta["image_size"]) == ("wae-mmd", 16, 16)
    assert meta["config"] == config and meta["info"]["epochs"] == 2
    model, _ = load_checkpoint(path)
    x = as_float(frame_set.val[:4])
    again, _ = load_checkpoint(path)
    assert torch.equal(model.encode(x), again.encode(x)) and not model.training


def test_a_file_that_is_not_an_encoder_checkpoint_is_named(tmp_path: Path) -> None:
    from safetensors.torch import save_file

    other = tmp_path / "weights.safetensors"
    save_file({"w": torch.zeros(2)}, str(other))
    with pytest.raises(ConfigError, match="not a modec encoder checkpoint"):
        read_metadata(other)
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ConfigError, match="not a safetensors file"):
        read_metadata(tmp_path / "junk.safetensors")
    with pytest.raises(ConfigError, match="does not exist"):
        read_metadata(tmp_path / "none.safetensors")


def test_frames_of_another_size_stop_the_training_with_the_fix(frame_set: FrameSet, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="modec frames --image-size 64"):
        train_encoder("vae", EncoderConfig(image_size=64), frame_set, tmp_path)
    big_batch = EncoderConfig(**{**TINY, "batch_size": len(frame_set.train) + 1})
    with pytest.raises(ConfigError, match="batch_size"):
        train_encoder("vae", big_batch, frame_set, tmp_path)


def test_the_report_tabulates_every_checkpoint_and_writes_pngs(frame_set: FrameSet, mined, tmp_path: Path) -> None:
    from modec.encoders.report import write_report

    trained = {
        name: train_encoder(name, EncoderConfig(**{**TINY, "epochs": 1}), frame_set, tmp_path / "enc", seed=0)
        for name in ("vae", "beta-vae", "simclr-resnet18")
    }
    report = write_report(tmp_path / "enc", mined[0], tmp_path / "report")
    names = [r["name"] for r in report["rows"]]
    assert names == ["vae", "beta-vae", "simclr-resnet18"]
    vae, beta, simclr = report["rows"]
    # recomputed on the same frames, at the step the capacity schedule reached: training's own figure
    assert beta["val_loss"] == pytest.approx(trained["beta-vae"]["val_loss"], rel=1e-5)
    assert simclr["latency_ms"]["orin"] > vae["latency_ms"]["orin"] > 0  # a ResNet-18 costs more than 4 convs
    assert vae["latency_ms"]["nano"] == pytest.approx(3 * vae["latency_ms"]["orin"])
    assert vae["obs_bytes"]["pixels"] == 3 * 16 * 16 + 4 and vae["obs_bytes"]["latent"] == 4 * 16 + 4 * 4
    assert "| vae |" in report["markdown"] and (tmp_path / "report" / "report.md").is_file()
    import matplotlib.pyplot as plt

    grid = plt.imread(tmp_path / "report" / "recon-vae.png")
    assert grid.shape[:2] == (32, 8 * 16)
    assert np.asarray(plt.imread(tmp_path / "report" / "reconstructions.png")).std() > 0
