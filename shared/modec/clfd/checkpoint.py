"""Checkpoints of a continual CLfD run: the hypernetwork, its config, every task learned and the ODE
solver it was learned with, in one safetensors file; read back to regenerate any task."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from safetensors import safe_open
from safetensors.torch import save as safetensors_bytes

from modec.clfd.config import (
    ClfdConfig,
    config_from_dict,
    config_to_dict,
)
from modec.clfd.data import Preprocessing, load_tasks
from modec.clfd.hypernetworks import HypernetBase, build_networks
from modec.clfd.node import ODE_METHODS, VectorField
from modec.clfd.training import PreparedTask, predict, prepare_task
from modec.files import atomic_write

Array = NDArray[np.float64]
CHECKPOINT_FORMAT = "modec.clfd.hypernet/1"


class CheckpointError(ValueError):
    """A checkpoint file is missing, damaged, or not in :data:`CHECKPOINT_FORMAT`."""


def _task_meta(prepared: PreparedTask) -> dict[str, Any]:
    t = prepared.task
    return {
        "name": t.name,
        "dataset": t.dataset,
        "stride": t.stride,
        "demos": list(t.demos),
        "preprocessing": prepared.preprocessing.to_dict(),
    }


def save(
    path: str | Path, hnet: HypernetBase, config: ClfdConfig, tasks: Sequence[PreparedTask], method: str = "rk4"
) -> Path:
    """Write the hypernetwork (Phi and every task embedding) as safetensors with JSON metadata.

    Metadata keys: ``format`` (:data:`CHECKPOINT_FORMAT`), ``config`` (:func:`config_to_dict`), ``task_names``, and
    ``tasks`` (per task: name, dataset, stride, demonstration indices, fitted :class:`~modec.clfd.data.Preprocessing`)
    and ``method``, the ODE solver the tasks were learned with (a field learned through Euler steps is regenerated
    with Euler steps).
    """
    if method not in ODE_METHODS:
        raise ValueError(f"unknown ODE method {method!r}; expected one of {ODE_METHODS}")
    if len(tasks) != len(hnet.task_embeddings):
        raise ValueError(f"{len(hnet.task_embeddings)} task embeddings but {len(tasks)} tasks to describe")
    path = Path(path)
    tensors = {k: v.detach().cpu().contiguous() for k, v in hnet.state_dict().items()}
    metadata = {
        "format": CHECKPOINT_FORMAT,
        "config": json.dumps(config_to_dict(config)),
        "task_names": json.dumps([t.name for t in tasks]),
        "tasks": json.dumps([_task_meta(t) for t in tasks]),
        "method": method,
    }
    data = safetensors_bytes(tensors, metadata=metadata)
    atomic_write(path, lambda f: f.write(data), fsync=False)  # an interrupted save never leaves half a file
    return path


@dataclass(eq=False)
class Checkpoint:
    """A loaded checkpoint: the config, the networks, and each task's data description and preprocessing."""

    config: ClfdConfig
    hnet: HypernetBase
    target: VectorField
    tasks: list[dict[str, Any]]
    method: str = "rk4"

    @property
    def task_names(self) -> list[str]:
        return [t["name"] for t in self.tasks]

    def preprocessing(self, task_id: int) -> Preprocessing:
        return Preprocessing.from_dict(self.tasks[task_id]["preprocessing"])

    def load_task(self, task_id: int, *, device: str | torch.device = "cpu") -> PreparedTask:
        """Reload task ``task_id``'s shipped data (same stride and demonstrations) with the stored preprocessing."""
        meta = self.tasks[task_id]
        (task,) = load_tasks(meta["dataset"], [meta["name"]], stride=meta["stride"], demos=meta["demos"])
        return prepare_task(task, self.preprocessing(task_id), device=device)

    def predict(self, task_id: int, method: str | None = None) -> tuple[Array, Array | None]:
        """Regenerate task ``task_id``'s trajectories from its demonstrations' starts, in original units, with the
        solver it was learned with unless ``method`` says otherwise."""
        return predict(self.hnet, self.target, task_id, self.load_task(task_id), method or self.method)


def load(path: str | Path) -> Checkpoint:
    """Read a :func:`save` checkpoint; :class:`CheckpointError` names a missing/damaged file or a format mismatch."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file {path} is missing")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
            names = f.keys()  # safe_open is not a mapping
            tensors = {k: f.get_tensor(k) for k in names}
    except Exception as e:  # safetensors raises SafetensorError, OSError, ... for a damaged file
        raise CheckpointError(f"checkpoint file {path} is damaged or not a safetensors file: {e}") from e
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"checkpoint file {path} has format {metadata.get('format')!r}; expected {CHECKPOINT_FORMAT!r}"
        )
    try:
        config = config_from_dict(json.loads(metadata["config"]))
        tasks = json.loads(metadata["tasks"])
        method = metadata.get("method", "rk4")  # checkpoints written before the solver was recorded: rk4
        if method not in ODE_METHODS:
            raise ValueError(f"unknown ODE method {method!r}")
        for meta in tasks:
            Preprocessing.from_dict(meta["preprocessing"])
    except (KeyError, TypeError, ValueError) as e:  # json.JSONDecodeError is a ValueError
        raise CheckpointError(f"checkpoint file {path} has malformed metadata: {e}") from e
    with torch.random.fork_rng(devices=[]):
        hnet, target = build_networks(config)
    for _ in tasks:
        hnet.add_task()
    try:
        hnet.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint file {path}: tensors do not match its stored config: {e}") from e
    return Checkpoint(config, hnet, target, tasks, method)
