"""modec.clfd.demos on real Meta-World: scripted-expert demonstrations, goal-relative and resampled, only
successful ones, as Tasks the trainer learns; their wire form round-trips and a malformed one is refused."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from pydantic import ValidationError

from modec.clfd.data import fit_preprocessing, normalised_time
from modec.clfd.demos import (
    CONTROL_DT_S,
    DATASET,
    DemoConfig,
    equilibrium_offset,
    from_message,
    record_demonstrations,
    resample,
    settle_index,
    to_message,
    to_task,
)
from modec.clfd.training import prepare_task
from modec.envs import MultiTaskEnv
from modec.errors import InvalidMessage
from modec.wire.codec import decode, decode_or_none, encode
from modec.wire.models import Demonstration

CONFIG = DemoConfig(points=30)


@pytest.fixture(scope="module")
def reach():  # three successful reach-v3 demonstrations and the episodes not kept
    return record_demonstrations(["reach-v3"], 0, 3, seed=0, config=CONFIG)


def test_reach_demonstrations_are_goal_relative_resampled_and_end_at_the_goal(reach) -> None:
    records, dropped = reach
    assert len(records) == 3 and dropped == {"failed": 0, "repeated_goals": 1}  # seed 0 repeats its 2nd goal
    goals = np.stack([r.goal for r in records])
    assert len({tuple(g) for g in goals}) == 3  # Meta-World moved the goal every episode
    for r in records:
        assert r.positions.shape == (30, 3) and np.array_equal(r.time, np.linspace(0, 1, 30))
        assert np.linalg.norm(r.positions[-1]) < 0.01  # the reach expert's hand ends at the goal
        assert np.linalg.norm(r.positions[0]) > 0.1
        assert 1 <= r.success_step <= r.steps < CONFIG.max_episode_steps and r.gripper == 0.0
    # goal-relative: different goals, one start of the hand (Meta-World resets it to the same place)
    starts = np.stack([r.positions[0] + r.goal for r in records])
    assert np.ptp(starts, axis=0).max() < 1e-3 and np.ptp(goals, axis=0).max() > 0.01


def test_a_recorded_task_is_what_the_trainer_learns(reach) -> None:
    records, _ = reach
    task = to_task(records)
    assert task.dataset == DATASET and task.quaternions is None and task.state_dim == 3
    assert task.positions.shape == (3, 30, 3) and task.stride == 1 and task.demos == (0, 1, 2)
    assert task.time[:, -1] == pytest.approx([r.steps * CONTROL_DT_S for r in records])
    assert normalised_time(task) == pytest.approx(np.linspace(0, 1, 30))
    prepared = prepare_task(task)
    assert prepared.states.shape == (3, 30, 3) and float(prepared.states[:, -1].abs().max()) == 0.0
    assert float(prepared.states.abs().max()) == pytest.approx(1.0)
    assert np.linalg.norm(equilibrium_offset(prepared.preprocessing)) < 0.01


def test_only_successful_episodes_are_demonstrations() -> None:
    # 20 steps are too few for the reach expert (it succeeds after about 50)
    with pytest.raises(ValueError, match="reach-v3: 0 demonstrations kept of 2 expert episodes.*2 failed"):
        record_demonstrations(
            ["reach-v3"], 0, 1, seed=0, config=DemoConfig(max_episode_steps=20, max_attempts_factor=2)
        )
    with MultiTaskEnv(["reach-v3"], [0], seed=0, max_episode_steps=20) as env:
        from modec.clfd.demos import record_episode

        assert record_episode(env, DemoConfig(max_episode_steps=20)) is None


def test_a_task_whose_hand_ends_at_no_fixed_offset_from_the_goal_is_refused() -> None:
    # push-v3 for Meta-World's whole 500 steps: the puck stays at the goal, the expert's hand wanders off after it
    records, _ = record_demonstrations(["push-v3"], 0, 3, seed=0, config=DemoConfig(points=30, max_episode_steps=500))
    with pytest.raises(ValueError, match="no fixed offset from the goal"):
        equilibrium_offset(fit_preprocessing(to_task(records)))


def test_resampling_and_settling() -> None:
    ramp = np.stack([np.arange(11.0), np.zeros(11), 2 * np.arange(11.0)], axis=-1)
    out, grid = resample(ramp, 6)
    assert np.allclose(out[:, 0], [0, 2, 4, 6, 8, 10]) and np.allclose(out[:, 2], 2 * out[:, 0])
    assert np.array_equal(grid, np.linspace(0, 1, 6))
    with pytest.raises(ValueError, match="steps >= 2"):
        resample(ramp[:1], 6)
    still = np.concatenate([np.linspace([0.0, 0, 0], [0.1, 0, 0], 5), np.full((5, 3), [0.1, 0, 0])])
    assert settle_index(still, 0.005) == 4 and settle_index(np.zeros((3, 3)), 0.005) == 0


def test_demonstrations_round_trip_on_the_wire_and_malformed_ones_are_refused(reach) -> None:
    record = reach[0][0]
    message = to_message(record, "demo-0", "abcd", 7)
    back = from_message(decode(encode(message), Demonstration))
    assert back.task == "reach-v3" and back.steps == record.steps and back.gripper == record.gripper
    assert np.allclose(back.positions, record.positions, atol=1e-6) and np.allclose(back.goal, record.goal)

    raw = msgpack.unpackb(encode(message))
    backwards = {**raw["time"], "data": message.time[::-1].tobytes()}
    for field, bad, why in (
        ("time", backwards, "time"),
        ("positions", {**raw["positions"], "shape": [10, 9]}, "positions"),
        ("steps", 0, "steps"),
        ("gripper", 2.0, "gripper"),
    ):
        payload = msgpack.packb({**raw, field: bad}, use_bin_type=True)
        with pytest.raises(InvalidMessage, match=why):
            decode(payload, Demonstration)
        assert decode_or_none(payload, Demonstration, "test") is None
    nan = message.positions.copy()
    nan[3, 1] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        Demonstration(**{**message.model_dump(), "positions": nan})
    with pytest.raises(ValidationError, match="float32"):
        Demonstration(**{**message.model_dump(), "positions": message.positions.astype(np.float64)})
