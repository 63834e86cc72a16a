"""Frames mined from Meta-World for the encoders (seed 002, 3.1.2), as a sharded dataset.

The seed took 14,235 RGB frames at 128 x 128, 10K from its simulator's self-driving mode and 5K
from manual driving, and held out 30% for validation. Ours come from the actors' own environment
(:class:`modec.envs.MultiTaskEnv` with ``obs="pixels"``: the ``corner`` camera and the fast
software-render recipe of STACK.md), in worker processes (one renderer each), played by
Meta-World's scripted experts (``metaworld.policies``, with Gaussian action noise so that
trajectories vary) or at random (uniform actions): the expert share of episodes is
``expert_share``, two thirds by default like the seed's 10K of 15K. A frame is kept every
``every`` steps of episodes of ``episode_steps`` steps, so consecutive kept frames differ.

The split is by whole episodes (frames of one episode are near-duplicates; split by frame, the
validation set would hold neighbours of training frames): episodes are shuffled with the seed and
taken for validation until they hold ``val_share`` (30%) of the frames.

On disk a dataset is a folder: ``manifest.json`` (format, image size, tasks, counts, settings and
every shard with its split, frame count and sha256) and shards ``<split>-<k>.npz``, each with
``frames`` uint8 (n, 3, S, S), channel first, the right way up, and per frame ``task_id``,
``episode``, ``step`` and ``expert``.
"""

from __future__ import annotations

import hashlib
import io
import math
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from modec.errors import ConfigError
from modec.files import atomic_write, read_json, write_json_atomic

FORMAT = "modec-frames/1"
MANIFEST = "manifest.json"
SPLITS = ("train", "val")


@dataclass(frozen=True)
class MiningPlan:
    """What to mine; ``episodes()`` fixes every episode's task, player and split from the seed."""

    tasks: tuple[str, ...]
    frames: int = 14_235
    image_size: int = 64
    episode_steps: int = 150
    every: int = 3
    expert_share: float = 2 / 3
    expert_noise: float = 0.3
    val_share: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ConfigError("frames: no task to mine")
        if self.frames < 2:
            raise ConfigError(f"frames = {self.frames}: must be >= 2 (one for each split)")
        if not 1 <= self.every <= self.episode_steps:
            raise ConfigError(f"every = {self.every}: must be in [1, episode_steps = {self.episode_steps}]")
        if not 0.0 <= self.expert_share <= 1.0 or not 0.0 < self.val_share < 1.0:
            raise ConfigError("expert_share must be in [0, 1] and val_share in (0, 1)")

    @property
    def per_episode(self) -> int:
        return self.episode_steps // self.every

    def episodes(self) -> list[dict]:
        """Every episode: index, task id (round-robin), expert or random, its frames, its split."""
        n = math.ceil(self.frames / self.per_episode)
        rng = np.random.default_rng([self.seed, 0xF4A])
        expert = rng.random(n) < self.expert_share
        counts = [self.per_episode] * n
        counts[-1] = self.frames - self.per_episode * (n - 1)
        val: set[int] = set()
        held = 0
        for e in rng.permutation(n):
            if held >= self.val_share * self.frames or len(val) == n - 1:
                break
            val.add(int(e))
            held += counts[e]
        return [
            {
                "episode": e,
                "task_id": e % len(self.tasks),
                "expert": bool(expert[e]),
                "frames": counts[e],
                "split": "val" if e in val else "train",
            }
            for e in range(n)
        ]


def _mine_job(plan: MiningPlan, episodes: list[dict]) -> dict[str, dict[str, np.ndarray]]:
    """In a worker process: play ``episodes`` (all of one task) and return their frames by split."""
    from modec.envs import MultiTaskEnv

    task_id = episodes[0]["task_id"]
    env = MultiTaskEnv(
        plan.tasks,
        [task_id],
        seed=plan.seed * 1000 + episodes[0]["episode"],
        max_episode_steps=plan.episode_steps,
        obs="pixels",
        image_size=plan.image_size,
    )
    pixels = 3 * plan.image_size**2
    out: dict[str, dict[str, list]] = {
        s: {k: [] for k in ("frames", "task_id", "episode", "step", "expert")} for s in SPLITS
    }
    try:
        for ep in episodes:
            rng = np.random.default_rng([plan.seed, ep["episode"], 0xE9])
            obs, kept, step = env.reset(), 0, 0
            while kept < ep["frames"]:
                if step % plan.every == 0:
                    rows = out[ep["split"]]
                    rows["frames"].append(obs[:pixels].reshape(3, plan.image_size, plan.image_size))
                    rows["task_id"].append(task_id)
                    rows["episode"].append(ep["episode"])
                    rows["step"].append(step)
                    rows["expert"].append(ep["expert"])
                    kept += 1
                if ep["expert"]:
                    action = env.expert_action(obs) + rng.normal(0.0, plan.expert_noise, env.action_dim)
                else:
                    action = rng.uniform(-1.0, 1.0, env.action_dim)
                result = env.step(np.clip(action, -1.0, 1.0).astype(np.float32))
                step += 1
                obs = env.reset() if result.terminated or result.truncated else result.next_obs
                if result.terminated or result.truncated:
                    step = 0  # a short episode: go on in a fresh one, counted as the same
    finally:
        env.close()
    dtypes = {"frames": np.uint8, "task_id": np.int16, "episode": np.int32, "step": np.int16, "expert": bool}
    return {
        split: {k: np.asarray(v, dtype=dtypes[k]) for k, v in rows.items()}
        for split, rows in out.items()
        if rows["frames"]
    }


def _write_shard(path: Path, arrays: dict[str, np.ndarray]) -> str:
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=True, **arrays)  # allow_pickle given (its default): no array can be taken for it
    data = buffer.getvalue()
    atomic_write(path, lambda f: f.write(data), fsync=False)
    return hashlib.sha256(data).hexdigest()


def mine(
    plan: MiningPlan,
    out: Path,
    workers: int = 2,
    episodes_per_job: int = 4,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Mine ``plan`` into the folder ``out`` (made; it must hold no dataset yet); return the manifest.

    ``progress(frames done, frames total)`` is called as jobs finish.
    """
    out = Path(out)
    if (out / MANIFEST).exists():
        raise ConfigError(f"{out} already holds a frame set ({MANIFEST}); choose another --out or remove it")
    out.mkdir(parents=True, exist_ok=True)
    episodes = plan.episodes()
    jobs: list[list[dict]] = []
    for task_id in range(len(plan.tasks)):  # one env per job: a job's episodes share a task
        mine_task = [e for e in episodes if e["task_id"] == task_id]
        jobs += [mine_task[i : i + episodes_per_job] for i in range(0, len(mine_task), episodes_per_job)]
    shards: list[dict] = []
    done = 0
    context = get_context("spawn")  # a fresh process per worker: one GL context each
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=context) as pool:
        futures = [pool.submit(_mine_job, plan, job) for job in jobs]
        for future in as_completed(futures):
            for split, arrays in future.result().items():
                name = f"{split}-{len(shards):05d}.npz"
                digest = _write_shard(out / name, arrays)
                shards.append({"file": name, "split": split, "frames": len(arrays["frames"]), "sha256": digest})
                done += len(arrays["frames"])
            if progress is not None:
                progress(done, plan.frames)
    shards.sort(key=lambda s: s["file"])
    counts = {s: sum(x["frames"] for x in shards if x["split"] == s) for s in SPLITS}
    manifest = {
        "format": FORMAT,
        "image_size": plan.image_size,
        "tasks": list(plan.tasks),
        "frames": sum(counts.values()),
        "splits": counts,
        "plan": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(plan).items()},
        "shards": shards,
    }
    write_json_atomic(out / MANIFEST, manifest)
    return manifest


@dataclass(frozen=True)
class FrameSet:
    """A mined dataset in memory: uint8 frames (n, 3, S, S) per split, and the manifest."""

    manifest: dict
    train: np.ndarray
    val: np.ndarray
    meta: dict[str, dict[str, np.ndarray]]

    @property
    def image_size(self) -> int:
        return int(self.manifest["image_size"])

    @classmethod
    def load(cls, folder: Path, verify: bool = True) -> FrameSet:
        """Read a folder written by :func:`mine`; ConfigError naming what is wrong with it."""
        folder = Path(folder)
        path = folder / MANIFEST
        if not path.is_file():
            raise ConfigError(
                f"{folder} is not a frame set: no {MANIFEST} (mine one with: modec frames --out {folder})"
            )
        manifest = read_json(path)
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            raise ConfigError(
                f"{path}: format {(manifest or {}).get('format') if isinstance(manifest, dict) else None!r}, "
                f"expected {FORMAT!r}"
            )
        parts: dict[str, list[dict[str, np.ndarray]]] = {s: [] for s in SPLITS}
        for shard in manifest["shards"]:
            file = folder / shard["file"]
            if not file.is_file():
                raise ConfigError(f"{folder}: shard {shard['file']} of the manifest is missing")
            data = file.read_bytes()
            if verify and hashlib.sha256(data).hexdigest() != shard["sha256"]:
                raise ConfigError(f"{file}: its sha256 differs from the manifest's (a damaged or replaced shard)")
            with np.load(io.BytesIO(data)) as arrays:
                parts[shard["split"]].append({k: arrays[k] for k in arrays.files})
        meta: dict[str, dict[str, np.ndarray]] = {}
        frames: dict[str, np.ndarray] = {}
        size = int(manifest["image_size"])
        for split in SPLITS:
            if not parts[split]:
                raise ConfigError(f"{folder}: no {split} frames")
            keys = parts[split][0].keys()
            joined = {k: np.concatenate([p[k] for p in parts[split]]) for k in keys}
            frames[split] = joined.pop("frames")
            if frames[split].shape[1:] != (3, size, size):
                raise ConfigError(
                    f"{folder}: {split} frames are {frames[split].shape[1:]}, the manifest says 3x{size}x{size}"
                )
            meta[split] = joined
        return cls(manifest, frames["train"], frames["val"], meta)


def minibatches(
    frames: np.ndarray, batch: int, rng: np.random.Generator, drop_last: bool = True
) -> Iterator[np.ndarray]:
    """One epoch of shuffled minibatches of ``frames``."""
    order = rng.permutation(len(frames))
    stop = len(order) - (len(order) % batch if drop_last and len(order) >= batch else 0)
    for start in range(0, stop, batch):
        yield frames[np.sort(order[start : start + batch])]
