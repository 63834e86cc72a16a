import numpy as np
import pytest
import torch

from modec.errors import ConfigError
from modec.sac.replay import ReplayBuffer

OBS_DIM, ACTION_DIM = 3, 2


def transitions(start: int, n: int) -> dict[str, np.ndarray]:
    """n transitions whose every field encodes its index i = start..start+n-1."""
    i = np.arange(start, start + n, dtype=np.float32)
    return {
        "obs": np.repeat(i[:, None], OBS_DIM, axis=1),
        "action": np.repeat(-i[:, None], ACTION_DIM, axis=1),
        "reward": 10 * i,
        "next_obs": np.repeat(i[:, None] + 0.5, OBS_DIM, axis=1),
        "terminated": (i % 3) == 0,
    }


def test_wrap_around_overwrites_oldest_in_order():
    buffer = ReplayBuffer(capacity=5, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    buffer.add_batch(**transitions(0, 3))
    buffer.add_batch(**transitions(3, 4))  # rows 3, 4 then wraps onto 0, 1
    assert len(buffer) == 5
    assert buffer.total_added == 7
    assert buffer.obs[:, 0].tolist() == [5, 6, 2, 3, 4]
    assert buffer.action[:, 1].tolist() == [-5, -6, -2, -3, -4]
    assert buffer.reward.tolist() == [50, 60, 20, 30, 40]
    assert buffer.next_obs[:, 2].tolist() == [5.5, 6.5, 2.5, 3.5, 4.5]
    assert buffer.terminated.tolist() == [False, True, False, True, False]
    # The next row written is the oldest one (2).
    buffer.add_batch(**transitions(7, 1))
    assert buffer.obs[:, 0].tolist() == [5, 6, 7, 3, 4]


def test_batch_larger_than_capacity_keeps_the_last_rows_in_ring_order():
    buffer = ReplayBuffer(capacity=4, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    buffer.add_batch(**transitions(0, 1))
    buffer.add_batch(**transitions(1, 10))  # 11 added in all; the survivors are 7..10
    assert len(buffer) == 4
    assert buffer.total_added == 11
    assert sorted(buffer.obs[:, 0].tolist()) == [7, 8, 9, 10]
    # Same storage as adding the rows one at a time.
    reference = ReplayBuffer(capacity=4, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    for i in range(11):
        reference.add_batch(**transitions(i, 1))
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        np.testing.assert_array_equal(getattr(buffer, name), getattr(reference, name))


def test_random_batch_sizes_match_one_at_a_time():
    rng = np.random.default_rng(1)
    buffer = ReplayBuffer(capacity=7, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    reference = ReplayBuffer(capacity=7, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    start = 0
    for n in rng.integers(0, 12, size=30):
        buffer.add_batch(**transitions(start, int(n)))
        for i in range(start, start + int(n)):
            reference.add_batch(**transitions(i, 1))
        start += int(n)
    np.testing.assert_array_equal(buffer.obs, reference.obs)
    np.testing.assert_array_equal(buffer.terminated, reference.terminated)
    assert (buffer.pos, len(buffer), buffer.total_added) == (
        reference.pos,
        len(reference),
        reference.total_added,
    )


def test_sample_draws_only_filled_rows_and_keeps_rows_together():
    buffer = ReplayBuffer(capacity=100, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    buffer.add_batch(**transitions(1, 10))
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
    a = ReplayBuffer(capacity=50, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=7)
    b = ReplayBuffer(capacity=50, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=7)
    for buffer in (a, b):
        buffer.add_batch(**transitions(0, 50))
    first, second = a.sample(16), b.sample(16)
    assert torch.equal(first["obs"], second["obs"])
    first["obs"].fill_(-1)
    assert (a.obs >= 0).all()


def test_sample_from_empty_buffer_and_bad_shapes_raise():
    buffer = ReplayBuffer(capacity=10, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    with pytest.raises(ValueError, match="empty"):
        buffer.sample(4)
    batch = transitions(0, 4)
    batch["action"] = batch["action"][:, :1]
    with pytest.raises(ValueError, match="action"):
        buffer.add_batch(**batch)
    batch = transitions(0, 4)
    batch["reward"] = batch["reward"][:, None]
    with pytest.raises(ValueError, match="reward"):
        buffer.add_batch(**batch)


def test_save_load_round_trip_restores_contents_position_and_sampler(tmp_path):
    buffer = ReplayBuffer(capacity=8, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=3)
    buffer.add_batch(**transitions(0, 11))
    buffer.sample(5)  # advance the sampler so its state matters
    path = tmp_path / "replay.npz"
    buffer.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"]  # no temp file left behind

    restored = ReplayBuffer(capacity=8, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=99)
    restored.load(path)
    for name in ("obs", "action", "reward", "next_obs", "terminated"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(buffer, name))
    assert (restored.pos, len(restored), restored.total_added) == (3, 8, 11)
    expected, got = buffer.sample(32), restored.sample(32)
    for name in expected:
        assert torch.equal(expected[name], got[name])
    buffer.add_batch(**transitions(11, 2))
    restored.add_batch(**transitions(11, 2))
    np.testing.assert_array_equal(restored.obs, buffer.obs)


def test_save_load_of_partly_filled_buffer(tmp_path):
    buffer = ReplayBuffer(capacity=100, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    buffer.add_batch(**transitions(0, 5))
    buffer.save(tmp_path / "replay.npz")
    buffer.add_batch(**transitions(5, 5))
    buffer.save(tmp_path / "replay.npz")  # overwrites
    restored = ReplayBuffer(capacity=100, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    restored.load(tmp_path / "replay.npz")
    assert len(restored) == 10
    assert restored.obs[:10, 0].tolist() == list(range(10))


@pytest.mark.parametrize(
    ("capacity", "obs_dim", "action_dim", "what"),
    [(8, OBS_DIM + 1, ACTION_DIM, "obs_dim"), (8, OBS_DIM, 1, "action_dim"), (9, 3, 2, "capacity")],
)
def test_load_into_differently_shaped_buffer_raises_config_error(tmp_path, capacity, obs_dim, action_dim, what):
    buffer = ReplayBuffer(capacity=8, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    buffer.add_batch(**transitions(0, 4))
    buffer.save(tmp_path / "replay.npz")
    other = ReplayBuffer(capacity=capacity, obs_dim=obs_dim, action_dim=action_dim, seed=0)
    with pytest.raises(ConfigError, match=what):
        other.load(tmp_path / "replay.npz")
    assert len(other) == 0


def test_load_of_foreign_npz_raises_config_error(tmp_path):
    np.savez(tmp_path / "other.npz", obs=np.zeros((2, OBS_DIM), np.float32))
    buffer = ReplayBuffer(capacity=8, obs_dim=OBS_DIM, action_dim=ACTION_DIM, seed=0)
    with pytest.raises(ConfigError, match="lacks"):
        buffer.load(tmp_path / "other.npz")
