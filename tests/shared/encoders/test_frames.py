from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from modec.encoders.frames import MANIFEST, FrameSet, MiningPlan, mine, minibatches
from modec.errors import ConfigError
from tests.shared.encoders.frames_plan import PLAN


def test_the_manifest_counts_every_frame_and_splits_30_percent_by_whole_episodes(mined, frame_set) -> None:
    _, manifest = mined
    assert manifest["frames"] == PLAN.frames == len(frame_set.train) + len(frame_set.val)
    assert manifest["splits"] == {"train": len(frame_set.train), "val": len(frame_set.val)}
    assert 0.3 <= len(frame_set.val) / PLAN.frames < 0.3 + PLAN.per_episode / PLAN.frames
    train_episodes, val_episodes = (set(frame_set.meta[s]["episode"].tolist()) for s in ("train", "val"))
    assert train_episodes and val_episodes and not train_episodes & val_episodes
    assert sum(s["frames"] for s in manifest["shards"]) == PLAN.frames


def test_frames_are_real_renders_of_every_task_by_experts_and_random_play(frame_set) -> None:
    frames = np.concatenate([frame_set.train, frame_set.val])
    assert frames.shape[1:] == (3, 16, 16) and frames.dtype == np.uint8
    assert frames.std() > 20  # a scene, not a blank buffer
    assert len({f.tobytes() for f in frames}) > 0.9 * len(frames)  # kept frames differ
    tasks = np.concatenate([frame_set.meta[s]["task_id"] for s in ("train", "val")])
    assert set(tasks.tolist()) == set(range(len(PLAN.tasks)))
    expert = np.concatenate([frame_set.meta[s]["expert"] for s in ("train", "val")])
    assert 0 < expert.mean() < 1


def test_the_split_and_players_follow_the_seed_only() -> None:
    assert PLAN.episodes() == MiningPlan(**{**PLAN.__dict__}).episodes()
    other = MiningPlan(**{**PLAN.__dict__, "seed": PLAN.seed + 1}).episodes()
    assert [e["split"] for e in other] != [e["split"] for e in PLAN.episodes()]


def test_a_damaged_shard_or_a_missing_one_is_named(mined, tmp_path: Path) -> None:
    folder, manifest = mined
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    shard = copy / manifest["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[-10] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(ConfigError, match="sha256"):
        FrameSet.load(copy)
    shard.unlink()
    with pytest.raises(ConfigError, match="missing"):
        FrameSet.load(copy)
    with pytest.raises(ConfigError, match="not a frame set"):
        FrameSet.load(tmp_path / "nothing")


def test_mining_refuses_a_folder_that_holds_a_frame_set(mined) -> None:
    folder, _ = mined
    assert (folder / MANIFEST).is_file()
    with pytest.raises(ConfigError, match="already holds"):
        mine(PLAN, folder)


def test_minibatches_cover_an_epoch_once() -> None:
    frames = np.arange(10)[:, None]
    seen = np.concatenate(list(minibatches(frames, 3, np.random.default_rng(0))))
    assert len(seen) == 9 and len(set(seen[:, 0].tolist())) == 9
