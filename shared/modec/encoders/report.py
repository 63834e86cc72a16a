"""``modec encoders report``: the seed's Tables 1 and 2 on our frames, reconstructions, latency.

For every checkpoint in a folder (``<name>.safetensors`` with its ``<name>.json`` history):

* Table 1 shape: parameters in all and those an actor runs, beside the seed's counts;
* Table 2 shape: the validation loss recomputed on the frame set's held-out frames (for an
  autoencoder the squared error summed over an image's pixels, of the deterministic code; for
  SimCLR the NT-Xent of two views), the epochs and wall time of its training, beside the seed's;
* the encoder's latency per device profile, charged by the cost model from the layers it runs
  (:mod:`modec.encoders.costs`), and its measured batch-1 wall time on this machine;
* the bytes of one observation before (the uint8 frame and the task one-hot) and after (the
  float32 latent and the one-hot);
* ``reconstructions.png`` (held-out frames over each autoencoder's reconstruction) and one
  ``recon-<name>.png`` each.

The seed's figures were measured on 128 px Donkey Car frames after 3000 epochs; ours are on
Meta-World's frames at the checkpoints' own size and epochs, so they compare in order, not in value.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modec.emulation.costs import catalog
from modec.emulation.devices import PROFILES
from modec.encoders.checkpoint import load_checkpoint
from modec.encoders.config import ENCODER_NAMES
from modec.encoders.costs import ENCODER_UNIT, encoder_unit
from modec.encoders.frames import FrameSet
from modec.encoders.training import parameter_counts, reconstruction_grid, validate
from modec.errors import ConfigError
from modec.files import read_json, write_json_atomic

SEED_PARAMETERS = {"simclr-resnet18": "11.7 M", "simclr-resnet50": "25 M"}
"""Table 1 of the seed: 1.9 M for every autoencoder."""
SEED_VAL_LOSS = {"aae": 49.8, "beta-vae": 70.9, "vae": 53.6, "vcae-maf": 220.1, "jigsaw-vae": 88.3, "wae-mmd": 48.3}
"""Table 2 of the seed (validation "cumulative loss"); SimCLR's are Table 3's NT-Xent."""
SEED_SIMCLR = {"simclr-resnet18": "3.74 (t 0.3, batch 512)", "simclr-resnet50": "-"}
DEVICES = ("orin", "xavier", "nano")


def host_ms(model: Any, image_size: int, repeats: int = 20) -> float:
    """Median wall time of one batch-1 ``encode`` on this machine."""
    x = torch.zeros(1, 3, image_size, image_size)
    times = []
    with torch.no_grad():
        model.encode(x)
        for _ in range(repeats):
            start = time.perf_counter()
            model.encode(x)
            times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def row_of(path: Path, frames: FrameSet) -> tuple[dict[str, Any], np.ndarray | None]:
    model, meta = load_checkpoint(path)
    size, n_tasks = meta["image_size"], len(frames.manifest["tasks"])
    if size != frames.image_size:
        raise ConfigError(f"{path} takes {size} px frames but {frames.image_size} px frames were given")
    history_path = path.with_suffix(".json")
    history = read_json(history_path) if history_path.is_file() else {}
    # the step its schedules reached (beta-VAE's capacity C): the objective it was trained to
    step = meta["info"].get("step", (history.get("history") or [{}])[-1].get("step", 0))
    val = validate(model, frames.val, meta["config"].batch_for(meta["name"]), step=step)
    unit = encoder_unit(model, size)
    units = catalog([unit])
    grid = frames.val[np.linspace(0, len(frames.val) - 1, 8).astype(int)]
    row = {
        "name": meta["name"],
        "parameters": parameter_counts(model),
        "seed_parameters": SEED_PARAMETERS.get(meta["name"], "1.9 M"),
        "val_loss": val["val_loss"],
        "recon": val.get("recon"),
        "val": val,
        "seed_val_loss": SEED_VAL_LOSS.get(meta["name"], SEED_SIMCLR.get(meta["name"])),
        "epochs": meta["info"].get("epochs"),
        "train_wall_s": history.get("wall_s"),
        "image_size": size,
        "latent_size": meta["latent_size"],
        "mmac": unit.macs / 1e6,
        "ops": len(unit.ops),
        "latency_ms": {d: PROFILES[d].unit_cost_ms(ENCODER_UNIT, units) for d in DEVICES},
        "host_ms": host_ms(model, size),
        "obs_bytes": {"pixels": 3 * size * size + n_tasks, "latent": 4 * meta["latent_size"] + 4 * n_tasks},
    }
    return row, reconstruction_grid(model, grid)


def _markdown(rows: list[dict[str, Any]], frames: FrameSet) -> str:
    size = frames.image_size
    lines = [
        f"# Encoders on {len(frames.val)} held-out Meta-World frames at {size} px",
        "",
        "## Table 1: parameters",
        "",
        "| encoder | parameters | on the device | seed (Table 1) |",
        "|---|---|---|---|",
        *(
            f"| {r['name']} | {r['parameters']['total']:,} | {r['parameters']['on_device']:,} "
            f"| {r['seed_parameters']} |"
            for r in rows
        ),
        "",
        "## Table 2: validation loss",
        "",
        "Validation loss: each model's own objective on the held-out frames (the seed's \"cumulative loss\"); "
        "reconstruction: the term every autoencoder shares, squared error summed over a frame's pixels "
        "(values in [0, 1]). SimCLR: NT-Xent of two views.",
        "",
        "| encoder | validation loss | reconstruction | epochs | training wall time (s) | seed (Table 2 / 3) |",
        "|---|---|---|---|---|---|",
        *(
            f"| {r['name']} | {r['val_loss']:.2f} | {'-' if r['recon'] is None else format(r['recon'], '.2f')} "
            f"| {r['epochs']} | "
            f"{'-' if r['train_wall_s'] is None else format(r['train_wall_s'], '.0f')} | {r['seed_val_loss']} |"
            for r in rows
        ),
        "",
        "## Encoder latency per device (cost model) and on this machine",
        "",
        "| encoder | MMAC | ops | " + " | ".join(f"{d} ms" for d in DEVICES) + " | host ms (measured) |",
        "|---|---|---|" + "---|" * len(DEVICES) + "---|",
        *(
            f"| {r['name']} | {r['mmac']:.1f} | {r['ops']} | "
            + " | ".join(f"{r['latency_ms'][d]:.2f}" for d in DEVICES)
            + f" | {r['host_ms']:.2f} |"
            for r in rows
        ),
        "",
        "## Bytes of one observation",
        "",
        "| encoder | pixels (uint8 frame + one-hot) | latent (float32 latent + one-hot) | ratio |",
        "|---|---|---|---|",
        *(
            f"| {r['name']} | {r['obs_bytes']['pixels']:,} | {r['obs_bytes']['latent']:,} | "
            f"{r['obs_bytes']['pixels'] / r['obs_bytes']['latent']:.1f}x |"
            for r in rows
        ),
    ]
    return "\n".join(lines) + "\n"


def write_report(encoders: Path, frames_dir: Path, out: Path) -> dict[str, Any]:
    """Write ``report.md``, ``report.json`` and the PNGs to ``out``; return the report."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = sorted(
        Path(encoders).glob("*.safetensors"),
        key=lambda p: (ENCODER_NAMES.index(p.stem) if p.stem in ENCODER_NAMES else 99, p.stem),
    )
    if not paths:
        raise ConfigError(
            f"{encoders} holds no encoder checkpoint (*.safetensors): train one with modec encoders train NAME"
        )
    frames = FrameSet.load(frames_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, grids, pngs = [], {}, []
    for path in paths:
        row, grid = row_of(path, frames)
        rows.append(row)
        if grid is not None:
            grids[row["name"]] = grid
            png = out / f"recon-{row['name']}.png"
            plt.imsave(png, grid)
            pngs.append(str(png))
    if grids:
        names = list(grids)
        originals = next(iter(grids.values()))[: frames.image_size]
        figure, axes = plt.subplots(len(names) + 1, 1, figsize=(8, 1.2 * (len(names) + 1)), squeeze=False)
        for ax, (label, image) in zip(
            axes[:, 0],
            [("held-out frames", originals)] + [(n, grids[n][frames.image_size :]) for n in names],
            strict=True,
        ):
            ax.imshow(image)
            ax.set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        figure.tight_layout()
        png = out / "reconstructions.png"
        figure.savefig(png, dpi=120)
        plt.close(figure)
        pngs.append(str(png))
    markdown = _markdown(rows, frames)
    (out / "report.md").write_text(markdown)
    report = {
        "frames": str(frames_dir),
        "image_size": frames.image_size,
        "rows": rows,
        "pngs": pngs,
        "markdown": markdown,
    }
    write_json_atomic(out / "report.json", {k: v for k, v in report.items() if k != "markdown"})
    return report
