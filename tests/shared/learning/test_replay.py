"""Tests for modec.learning.replay.ReplayBuffer over a policy's transition spec."""

import numpy as np
import pytest
import torch

from modec.errors import ConfigError
from modec.learning.replay import ReplayBuffer
from modec.transitions import Column, TransitionSpec

OBS_DIM, ACTION_DIM = 3, 2


def spec_of(obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM) -> TransitionSpec:
    return TransitionSpec.of(obs_dim, action_dim, executed=[Column("module_mask", "bool", (2, 2))])


def make_buffer(capacity: int, seed: int = 0, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM) -> ReplayBuffer:
    return ReplayBuffer(spec_of(obs_dim, action_dim), capacity=capacity, seed=seed)


def transitions(start: int, n: int) -> dict[str, np.ndarray]:
    """n transitions whose every field encodes its index i = start..start+n-1."""
    i = np.arange(start, start + n, dtype=np.float32)
    columns = spec_of().allocate(n, spec_of().replay)
    columns.update(
        obs=np.repeat(i[:, None], OBS_DIM, axis=1),
        action=np.repeat(-i[:, None], ACTION_DIM, axis=1),
        reward=10 * i,
        next_obs=np.repeat(i[:, None] + 0.5, OBS_DIM, axis=1),
        terminated=(i % 3) == 0,
        constraint_ms=i + 0.25,
        deadline_miss=(i % 2) == 1,
        env_step=np.arange(start, start + n, dtype=np.int64),
    )
    columns["module_mask"][:, 0, 0] = (np.arange(start, start + n) % 4) == 0
    return columns


def col(buffer: ReplayBuffer, name: str) -> np.ndarray:
    return buffer.storage[name]


def test_wrap_around_overwrites_oldest_in_order():
    buffer = make_buffer(5, seed=0)
    buffer.add(transitions(0, 3))
    buffer.add(transitions(3, 4))  # rows 3, 4 then wraps onto 0, 1
    assert len(buffer) == 5
    assert buffer.total_added == 7
    assert col(buffer, "obs")[:, 0].tolist() == [5, 6, 2, 3, 4]
    assert col(buffer, "action")[:, 1].tolist() == [-5, -6, -2, -3, -4]
    assert col(buffer, "reward").tolist() == [50, 60, 20, 30, 40]
    assert col(buffer, "next_obs")[:, 2].tolist() == [5.5, 6.5, 2.5, 3.5, 4.5]
    assert col(buffer, "terminated").tolist() == [False, True, False, True, False]
    # The next row written is the oldest one (2).
    buffer.add(transitions(7, 1))
    assert col(buffer, "obs")[:, 0].tolist() == [5, 6, 7, 3, 4]


def test_batch_larger_than_capacity_keeps_the_last_rows_in_ring_order():
    buffer = make_buffer(4, seed=0)
    buffer.add(transitions(0, 1))
    buffer.add(transitions(1, 10))  # 11 added in all; the survivors are 7..10
    assert len(buffer) == 4
    assert buffer.total_added == 11
    assert sorted(col(buffer, "obs")[:, 0].tolist()) == [7, 8, 9, 10]
    # Same storage as adding the rows one at a time.
    reference = make_buffer(4, seed=0)
    for i in range(11):
        reference.add(transitions(i, 1))
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        np.testing.assert_array_equal(col(buffer, name), col(reference, name))


def test_random_batch_sizes_match_one_at_a_time():
    rng = np.random.default_rng(1)
    buffer = make_buffer(7, seed=0)
    reference = make_buffer(7, seed=0)
    start = 0
    for n in rng.integers(0, 12, size=30):
        buffer.add(transitions(start, int(n)))
        for i in range(start, start + int(n)):
            reference.add(transitions(i, 1))
        start += int(n)
    np.testing.assert_array_equal(col(buffer, "obs"), col(reference, "obs"))
    np.testing.assert_array_equal(col(buffer, "terminated"), col(reference, "terminated"))
    assert (buffer.pos, len(buffer), buffer.total_added) == (
        reference.pos,
        len(reference),
        reference.total_added,
    )


def test_sample_draws_only_filled_rows_and_keeps_rows_together():
    buffer = make_buffer(100, seed=0)
    buffer.add(transitions(1, 10))
    minibatch = buffer.sample(2000)
    index = minibatch["obs"][:, 0]
    assert set(index.tolist()) == set(range(1, 11))  # every filled row, no empty (zero) row
    torch.testing.assert_close(minibatch["reward"], 10 * index)
    torch.testing.assert_close(minibatch["action"][:, 0], -index)
    torch.testing.assert_close(minibatch["next_obs"][:, 1], index + 0.5)
    assert torch.equal(minibatch["terminated"], (index % 3) == 0)
    assert minibatch["obs"].shape == (2000, OBS_DIM)
    assert minibatch["action"].shape == (2000, ACTION_DIM)
    assert minibatch["obs"].dtype == torch.float32
    assert minibatch["terminated"].dtype == torch.bool


def test_sample_is_seeded_and_does_not_alias_storage():
    a = make_buffer(50, seed=7)
    b = make_buffer(50, seed=7)
    for buffer in (a, b):
        buffer.add(transitions(0, 50))
    first, second = a.sample(16), b.sample(16)
    assert torch.equal(first["obs"], second["obs"])
    first["obs"].fill_(-1)
    assert (col(a, "obs") >= 0).all()


def test_sample_from_empty_buffer_and_bad_shapes_raise():
    buffer = make_buffer(10, seed=0)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample(4)
    batch = transitions(0, 4)
    batch["action"] = batch["action"][:, :1]
    with pytest.raises(ValueError, match="action"):
        buffer.add(batch)
    batch = transitions(0, 4)
    batch["reward"] = batch["reward"][:, None]
    with pytest.raises(ValueError, match="reward"):
        buffer.add(batch)


def test_save_load_round_trip_restores_contents_position_and_sampler(tmp_path):
    buffer = make_buffer(8, seed=3)
    buffer.add(transitions(0, 11))
    buffer.sample(5)  # advance the sampler so its state matters
    path = tmp_path / "replay.npz"
    buffer.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"]  # no temp file left behind

    restored = make_buffer(8, seed=99)
    restored.load(path)
    for name in buffer.storage:
        np.testing.assert_array_equal(col(restored, name), col(buffer, name))
    assert (restored.pos, len(restored), restored.total_added) == (3, 8, 11)
    expected, got = buffer.sample(32), restored.sample(32)
    for name in expected:
        assert torch.equal(expected[name], got[name])
    buffer.add(transitions(11, 2))
    restored.add(transitions(11, 2))
    np.testing.assert_array_equal(col(restored, "obs"), col(buffer, "obs"))


def test_save_load_of_partly_filled_buffer(tmp_path):
    buffer = make_buffer(100, seed=0)
    buffer.add(transitions(0, 5))
    buffer.save(tmp_path / "replay.npz")
    buffer.add(transitions(5, 5))
    buffer.save(tmp_path / "replay.npz")  # overwrites
    restored = make_buffer(100, seed=0)
    restored.load(tmp_path / "replay.npz")
    assert len(restored) == 10
    assert col(restored, "obs")[:10, 0].tolist() == list(range(10))


@pytest.mark.parametrize(
    ("capacity", "obs_dim", "action_dim", "what"),
    [(8, OBS_DIM + 1, ACTION_DIM, "columns"), (8, OBS_DIM, 1, "columns"), (9, 3, 2, "capacity")],
)
def test_load_into_differently_shaped_buffer_raises_config_error(tmp_path, capacity, obs_dim, action_dim, what):
    buffer = make_buffer(8, seed=0)
    buffer.add(transitions(0, 4))
    buffer.save(tmp_path / "replay.npz")
    other = make_buffer(capacity, obs_dim=obs_dim, action_dim=action_dim)
    with pytest.raises(ConfigError, match=what):
        other.load(tmp_path / "replay.npz")
    assert len(other) == 0


def test_load_of_foreign_npz_raises_config_error(tmp_path):
    np.savez(tmp_path / "other.npz", obs=np.zeros((2, OBS_DIM), np.float32))
    buffer = make_buffer(8, seed=0)
    with pytest.raises(ConfigError, match="no header"):
        buffer.load(tmp_path / "other.npz")


def test_every_column_of_the_spec_is_kept_and_sampled_per_row():
    buffer = make_buffer(50)
    buffer.add(transitions(0, 40))
    minibatch = buffer.sample(500, columns=["obs", "constraint_ms", "deadline_miss", "module_mask", "device_id"])
    assert set(minibatch) == {"obs", "constraint_ms", "deadline_miss", "module_mask", "device_id"}
    index = minibatch["obs"][:, 0]
    torch.testing.assert_close(minibatch["constraint_ms"], index + 0.25)
    assert torch.equal(minibatch["deadline_miss"], (index % 2) == 1)
    # each row keeps its own mask (masks are per sample, not per minibatch)
    assert torch.equal(minibatch["module_mask"][:, 0, 0], (index % 4) == 0)
    assert minibatch["module_mask"].shape == (500, 2, 2)
    assert len(set(minibatch["module_mask"][:, 0, 0].tolist())) == 2
    with pytest.raises(ValueError, match="no columns"):
        buffer.sample(4, columns=["latency_ms"])


def test_a_missing_column_is_refused():
    buffer = make_buffer(10)
    rows = transitions(0, 3)
    del rows["constraint_ms"]
    with pytest.raises(ValueError, match="constraint_ms"):
        buffer.add(rows)
    assert len(buffer) == 0


def test_filled_rows_read_oldest_first():
    buffer = make_buffer(5)
    buffer.add(transitions(0, 7))
    assert buffer["env_step"].tolist() == [2, 3, 4, 5, 6]
