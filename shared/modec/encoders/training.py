"""Offline training of one encoder on a mined frame set (``modec encoders train NAME``).

One loop for every model: shuffled minibatches of the training frames for ``epochs`` passes (and
then a model's further phases, e.g. VCAE's flow), the validation figures over every held-out
frame before training and after each epoch, a checkpoint after each epoch (an interrupted run
keeps its last one), train and validation losses and a grid of held-out frames over their
reconstructions to the telemetry (Rerun): ``encoders/<name>/train/<figure>`` on the
``encoder_step`` timeline, ``encoders/<name>/val/<figure>`` and ``encoders/<name>/reconstructions``
on ``epoch`` too. The history, with the wall time of each epoch, goes to ``<name>.json`` beside
the checkpoint.
"""

from __future__ import annotations

import logging
import math
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modec.encoders import make_model
from modec.encoders.checkpoint import save_checkpoint
from modec.encoders.config import EncoderConfig
from modec.encoders.frames import FrameSet, minibatches
from modec.errors import ConfigError
from modec.files import write_json_atomic
from modec.reporting.telemetry import RecordingTelemetry, Telemetry

log = logging.getLogger(__name__)
GRID_FRAMES = 8
CALIBRATION_FRAMES = 256  # training frames that recompute batch-norm statistics before a validation
TRAIN_LOG_EVERY = 10


def as_float(frames: np.ndarray) -> torch.Tensor:
    """uint8 (B, 3, S, S) -> float in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(frames)).float().div_(255.0)


@torch.no_grad()
def validate(model: Any, frames: np.ndarray, batch: int, step: int) -> dict[str, float]:
    """Every figure of ``model.evaluate`` averaged over all of ``frames`` (weighted by batch size).

    The frames are taken in one fixed shuffled order: held-out frames are stored episode by episode,
    and a minibatch of one episode's near-duplicates would be a much harder contrastive task than
    the shuffled minibatches of training."""
    frames = frames[np.random.default_rng(0).permutation(len(frames))]
    was_training = model.training
    model.eval()
    totals: dict[str, float] = defaultdict(float)
    used = 0
    with torch.random.fork_rng():  # the same noise (samples, priors, permutations) at every validation
        torch.manual_seed(0)
        for start in range(0, len(frames), batch):
            chunk = frames[start : start + batch]
            if len(chunk) < 2:  # batch statistics (MMD, contrastive pairs) need two frames
                continue
            for key, value in model.evaluate(as_float(chunk), step).items():
                totals[key] += value * len(chunk)
            used += len(chunk)
    model.train(was_training)
    return {k: v / used for k, v in totals.items()}


@torch.no_grad()
def reconstruction_grid(model: Any, frames: np.ndarray) -> np.ndarray | None:
    """Frames (top row) over their reconstructions (bottom row), (2S, n S, 3) uint8; None without a decoder."""
    was_training = model.training
    model.eval()
    x = as_float(frames)
    x_hat = model.reconstruct(x)
    model.train(was_training)
    if x_hat is None:
        return None
    rows = [torch.cat(list(t.permute(0, 2, 3, 1)), dim=1) for t in (x, x_hat.clamp(0, 1))]
    return (torch.cat(rows, dim=0).numpy() * 255).round().astype(np.uint8)


def parameter_counts(model: Any) -> dict[str, int]:
    """All parameters, and those of what an actor runs (the layers ``encode`` executes)."""
    from modec.encoders.costs import on_device_parameters

    total = sum(p.numel() for p in model.parameters())
    return {"total": total, "on_device": on_device_parameters(model, model.config.image_size)}


def train_encoder(
    name: str,
    config: EncoderConfig,
    frames: FrameSet,
    out: Path,
    seed: int = 0,
    telemetry: Telemetry | None = None,
    max_seconds: float | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    stop: Callable[[list[dict[str, Any]]], bool] | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Train ``name`` on ``frames``; write ``out/<name>.safetensors`` and ``out/<name>.json``.

    ``max_steps`` stops training early after that many minibatch steps (counted over every phase),
    ``max_seconds`` after that much wall time (at the next minibatch); the epoch is then validated
    and saved as it stands. So does ``stop(history)`` returning True after an epoch (``history[0]``
    is the validation before training, ``history[-1]`` the epoch just ended). A step budget stops
    at the same point on any machine; a time budget does not.
    Returns the summary written to the JSON.
    """
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"max_steps must be at least 1, got {max_steps}")
    if frames.image_size != config.image_size:
        raise ConfigError(
            f"the frames are {frames.image_size} px but encoder.image_size is {config.image_size}: mine frames at "
            f"that size (modec frames --image-size {config.image_size}) or set --encoder.image-size {frames.image_size}"
        )
    batch_size = config.batch_for(name)
    if len(frames.train) < batch_size:
        raise ConfigError(
            f"encoder.batch_size = {batch_size} is more than the {len(frames.train)} training frames: "
            "lower it or mine more frames"
        )
    telemetry = telemetry if telemetry is not None else RecordingTelemetry()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = make_model(name, config)
    model.make_optimisers()
    out.mkdir(parents=True, exist_ok=True)
    checkpoint, summary_path = out / f"{name}.safetensors", out / f"{name}.json"
    grid_frames = frames.val[np.linspace(0, len(frames.val) - 1, GRID_FRAMES).astype(int)]
    root = f"encoders/{name}"
    steps_per_epoch = len(frames.train) // batch_size
    total = sum(model.phase_epochs(p) for p in model.PHASES) * steps_per_epoch
    started, step, epoch, stopped_early = time.monotonic(), 0, 0, False

    def record_epoch(phase: str, train: dict[str, float], epoch_s: float) -> dict[str, Any]:
        calibration = minibatches(frames.train, batch_size, np.random.default_rng(seed + 1))
        batches = -(-CALIBRATION_FRAMES // batch_size)
        model.calibrate([as_float(b) for _, b in zip(range(batches), calibration, strict=False)])
        val = validate(model, frames.val, batch_size, step)
        entry = {"phase": phase, "epoch": epoch, "step": step, "epoch_s": epoch_s, "wall_s": time.monotonic() - started}
        entry |= {"train": train, "val": val}
        for key, value in val.items():
            telemetry.scalar(f"{root}/val/{key}", value, {"encoder_step": step, "epoch": epoch})
        grid = reconstruction_grid(model, grid_frames)
        if grid is not None:
            telemetry.image(f"{root}/reconstructions", grid, {"encoder_step": step, "epoch": epoch})
        return entry

    history = [record_epoch("start", {}, 0.0)]
    log.info("%s: validation before training %s", name, _brief(history[0]["val"]))
    for phase in model.PHASES:
        for _ in range(model.phase_epochs(phase)):
            epoch_started, count = time.monotonic(), 0
            sums: defaultdict[str, float] = defaultdict(float)
            for batch in minibatches(frames.train, batch_size, rng):
                stats = model.train_step(as_float(batch), step, phase)
                step, count = step + 1, count + 1
                for key, value in stats.items():
                    sums[key] += value
                if step % TRAIN_LOG_EVERY == 0:
                    for key, value in stats.items():
                        telemetry.scalar(f"{root}/train/{key}", value, {"encoder_step": step})
                if progress is not None:
                    progress(step, total, f"{phase} epoch {epoch + 1} {_brief(stats)}")
                if (max_steps is not None and step >= max_steps) or (
                    max_seconds is not None and time.monotonic() - started > max_seconds
                ):
                    stopped_early = True
                    break
            if not all(math.isfinite(v) for v in sums.values()):
                raise ConfigError(f"{name}: training diverged (a loss is not finite); lower --encoder.lr")
            epoch += 1
            entry = record_epoch(
                phase, {k: v / max(count, 1) for k, v in sums.items()}, time.monotonic() - epoch_started
            )
            history.append(entry)
            log.info(
                "%s: %s epoch %d (%.1f s): validation %s", name, phase, epoch, entry["epoch_s"], _brief(entry["val"])
            )
            stopped_early = stopped_early or (stop is not None and stop(history))
            summary = _summary(name, config, frames, model, history, seed, stopped_early, time.monotonic() - started)
            info = {k: summary[k] for k in ("epochs", "val_loss", "frames", "seed")}
            save_checkpoint(checkpoint, model, {**info, "step": step})  # step: where schedules (beta-VAE's C) stand
            write_json_atomic(summary_path, summary)
            if stopped_early:
                return summary
    return summary


def _summary(
    name: str,
    config: EncoderConfig,
    frames: FrameSet,
    model: Any,
    history: list[dict],
    seed: int,
    stopped_early: bool,
    wall_s: float,
) -> dict[str, Any]:
    trained = [h for h in history if h["phase"] == "train"]
    return {
        "name": name,
        "config": config.model_dump(mode="json"),
        "parameters": parameter_counts(model),
        "frames": {"train": len(frames.train), "val": len(frames.val), "image_size": frames.image_size},
        "seed": seed,
        "epochs": len(trained),
        "stopped_early": stopped_early,
        "wall_s": wall_s,
        "val_loss_start": history[0]["val"]["val_loss"],
        "val_loss": trained[-1]["val"]["val_loss"] if trained else history[0]["val"]["val_loss"],
        "history": history,
    }


def _brief(figures: dict[str, float]) -> str:
    return " ".join(f"{k} {v:.4g}" for k, v in list(figures.items())[:3])
