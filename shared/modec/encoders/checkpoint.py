"""An encoder checkpoint: one safetensors file whose metadata says what it holds.

The metadata records the format (``modec-encoder/1``), the encoder's ``name``, ``latent_size`` and
``image_size``, its whole :class:`EncoderConfig` (JSON), the epochs trained and the last
validation loss, and the frame set it was trained on; the tensors are the model's state dict
(encoder, and decoder, flow, heads or discriminators where it has them), so the report can
reconstruct frames and an actor can run the encoder alone.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from modec.encoders.config import ENCODER_NAMES, EncoderConfig
from modec.errors import ConfigError
from modec.files import atomic_write

FORMAT = "modec-encoder/1"


def save_checkpoint(path: Path, model: Any, info: dict[str, Any]) -> None:
    """Write ``model`` (a FrameModel) and ``info`` (JSON-able) atomically to ``path``."""
    from safetensors.torch import save

    config: EncoderConfig = model.config
    metadata = {
        "format": FORMAT,
        "name": model.NAME,
        "latent_size": str(config.latent_size),
        "image_size": str(config.image_size),
        "config": config.model_dump_json(),
        "info": json.dumps(info),
    }
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    data = save(tensors, metadata=metadata)
    atomic_write(path, lambda f: f.write(data), fsync=False)


def read_metadata(path: Path) -> dict[str, Any]:
    """The checkpoint's metadata, parsed; ConfigError naming the file when it is not one of ours."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"encoder checkpoint {path} does not exist (write one with: modec encoders train NAME)")
    try:
        with safe_open(str(path), "pt") as f:
            metadata = f.metadata() or {}
    except Exception as exc:  # safetensors raises its own error types for a damaged header
        raise ConfigError(f"{path} is not a safetensors file: {exc}") from None
    if metadata.get("format") != FORMAT:
        raise ConfigError(
            f"{path} is not a modec encoder checkpoint (format {metadata.get('format')!r}, expected {FORMAT!r})"
        )
    if metadata.get("name") not in ENCODER_NAMES:
        raise ConfigError(f"{path}: unknown encoder {metadata.get('name')!r}")
    return {
        "name": metadata["name"],
        "latent_size": int(metadata["latent_size"]),
        "image_size": int(metadata["image_size"]),
        "config": EncoderConfig.model_validate_json(metadata["config"]),
        "info": json.loads(metadata.get("info", "{}")),
    }


def load_checkpoint(path: Path) -> tuple[Any, dict[str, Any]]:
    """The trained model (eval mode, no gradients) and its metadata."""
    from safetensors.torch import load_file

    from modec.encoders import make_model

    meta = read_metadata(path)
    model = make_model(meta["name"], meta["config"])
    try:
        model.load_state_dict(load_file(str(path)))
    except RuntimeError as exc:
        raise ConfigError(f"{path}: its tensors do not fit a {meta['name']} of its own config: {exc}") from None
    model.eval().requires_grad_(False)
    return model, meta
