"""Checkpoints: one safetensors file of tensors plus one JSON file of metadata, written atomically.

The JSON is written last and names the sha256 of the safetensors file, so a crash between the two
writes leaves a pair that ``load_checkpoint`` detects instead of silently resuming from a mix.
With ``keep_previous`` the pair being replaced is first kept in ``previous/`` (hard links, then one
directory rename), and ``load_checkpoint`` falls back to it when the newest pair is torn: a learner
killed while checkpointing resumes from the checkpoint before. Nothing here unpickles.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import safetensors.torch
import torch

from modec.errors import ConfigError
from modec.files import atomic_write

TENSORS_FILE = "checkpoint.safetensors"
METADATA_FILE = "checkpoint.json"
FORMAT_VERSION = 1
PREVIOUS = "previous"

log = logging.getLogger(__name__)


def save_checkpoint(
    directory: str | os.PathLike[str],
    tensors: dict[str, torch.Tensor],
    metadata: dict[str, Any],
    keep_previous: bool = False,
) -> Path:
    """Write ``tensors`` and JSON-able ``metadata`` into ``directory``; return the JSON's path.

    ``keep_previous``: the checkpoint there now is kept in ``directory/previous/`` until this one
    is complete (it stays there after: the next save replaces it)."""
    directory = Path(directory)
    if keep_previous:
        _keep_previous(directory)
    data = safetensors.torch.save({name: t.detach().contiguous() for name, t in tensors.items()})
    atomic_write(directory / TENSORS_FILE, lambda file: file.write(data))
    record = {
        "format": FORMAT_VERSION,
        "tensors_file": TENSORS_FILE,
        "tensors_sha256": hashlib.sha256(data).hexdigest(),
        "metadata": metadata,
    }
    text = json.dumps(record, indent=1, sort_keys=True).encode()
    return atomic_write(directory / METADATA_FILE, lambda file: file.write(text))


def _keep_previous(directory: Path) -> None:
    """Hard-link the current pair into ``previous/`` (a whole pair, or nothing, is ever there)."""
    tensors_path, metadata_path = directory / TENSORS_FILE, directory / METADATA_FILE
    if not (tensors_path.exists() and metadata_path.exists()):
        return
    try:
        _load_pair(directory)  # a torn pair is not worth keeping over the previous one
    except ConfigError:
        return
    staging, previous, old = directory / f".{PREVIOUS}.new", directory / PREVIOUS, directory / f".{PREVIOUS}.old"
    for path in (staging, old):
        shutil.rmtree(path, ignore_errors=True)
    staging.mkdir()
    for path in (tensors_path, metadata_path):
        os.link(path, staging / path.name)
    if previous.exists():
        previous.rename(old)
    staging.rename(previous)
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(
    directory: str | os.PathLike[str],
) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
    """The ``(tensors, metadata)`` saved in ``directory``; None if there is no checkpoint.

    Raises ConfigError if only one of the two files exists, or they do not belong together, and
    no whole previous checkpoint (``directory/previous/``) is there to fall back to.
    """
    directory = Path(directory)
    try:
        return _load_pair(directory)
    except ConfigError as error:
        previous = directory / PREVIOUS
        if not (previous / METADATA_FILE).exists():
            raise
        loaded = _load_pair(previous)
        log.warning("%s; resuming from the previous checkpoint in %s", error, previous)
        return loaded


def _load_pair(directory: Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
    """The pair in ``directory`` itself (no fallback)."""
    tensors_path, metadata_path = directory / TENSORS_FILE, directory / METADATA_FILE
    if not tensors_path.exists() and not metadata_path.exists():
        return None
    if not metadata_path.exists():
        raise ConfigError(f"{tensors_path} has no {METADATA_FILE} beside it (torn checkpoint)")
    try:
        record = json.loads(metadata_path.read_text())
        expected_sha = record["tensors_sha256"]
        metadata = record["metadata"]
    except (ValueError, KeyError, TypeError) as error:
        raise ConfigError(f"{metadata_path} is not a modec checkpoint record: {error}") from error
    if record.get("format") != FORMAT_VERSION:
        raise ConfigError(f"{metadata_path}: format {record.get('format')}, need {FORMAT_VERSION}")
    if not tensors_path.exists():
        raise ConfigError(f"{metadata_path} names {TENSORS_FILE}, which is missing")
    data = tensors_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != expected_sha:
        raise ConfigError(
            f"{tensors_path} does not match the sha256 in {metadata_path} (torn checkpoint); "
            "restore both files from one save or delete them to start fresh"
        )
    return safetensors.torch.load(data), metadata


# Nested state (module and optimiser state dicts) <-> flat tensors + a JSON tree.
# The tree keeps every non-tensor leaf and the container types (dict keys may be ints, as in an
# optimiser's ``state``; ``betas`` is a tuple); each tensor leaf becomes {"tensor": "<path>"}.


def flatten_state(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split nested ``state`` into flat ``{path: tensor}`` and a JSON-able tree to rebuild it."""
    tensors: dict[str, torch.Tensor] = {}

    def encode(value: Any, path: str) -> Any:
        child = f"{path}/" if path else ""
        if isinstance(value, torch.Tensor):
            if path in tensors:
                raise ValueError(f"two tensors would be stored as {path!r}")
            tensors[path] = value
            return {"tensor": path}
        if isinstance(value, dict):
            for key in value:
                if not isinstance(key, str | int) or isinstance(key, bool):
                    raise TypeError(f"{path}: dict key {key!r} must be a str or an int")
            return {"dict": [[key, encode(item, f"{child}{key}")] for key, item in value.items()]}
        if isinstance(value, list | tuple):
            kind = "list" if isinstance(value, list) else "tuple"
            return {kind: [encode(item, f"{child}{i}") for i, item in enumerate(value)]}
        if value is None or isinstance(value, bool | int | float | str):
            return value
        raise TypeError(f"{path}: cannot store a {type(value).__name__} in a checkpoint")

    tree = encode(state, "")
    return tensors, {"tree": tree}


def unflatten_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """Rebuild the nested state that ``flatten_state`` split into ``tensors`` and ``meta``."""

    def decode(node: Any) -> Any:
        if not isinstance(node, dict):
            return node
        if "tensor" in node:
            name = node["tensor"]
            if name not in tensors:
                raise ConfigError(f"checkpoint lacks tensor {name!r}")
            return tensors[name]
        if "dict" in node:
            return {key: decode(item) for key, item in node["dict"]}
        if "list" in node:
            return [decode(item) for item in node["list"]]
        if "tuple" in node:
            return tuple(decode(item) for item in node["tuple"])
        raise ConfigError(f"checkpoint tree has an unknown node {sorted(node)}")

    return decode(meta["tree"])
