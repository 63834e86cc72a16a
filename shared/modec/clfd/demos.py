"""Meta-World scripted-expert demonstrations for continual learning from demonstration (seed 001, issue 11).

:func:`record_demonstrations` plays a task's scripted expert (:meth:`modec.envs.MultiTaskEnv.expert_action`) and
keeps, per successful episode, the end-effector trajectory as a :class:`DemoRecord`; :func:`to_task` stacks a task's
records into a :class:`modec.clfd.data.Task` (dataset ``"metaworld"``, 3-d positions, no quaternions), which
:func:`modec.clfd.training.prepare_task` and :func:`~modec.clfd.training.train_task` learn directly.

What a demonstration is, each choice with its reason:

1. **Positions: the hand, goal-relative.** ``obs[0:3]`` is the hand (``SawyerXYZEnv.get_endeff_pos``) and
   ``obs[36:39]`` the goal (``_get_pos_goal``) in Meta-World v3's 39-d observation (``_get_obs`` stacks hand,
   gripper, objects, the previous frame and the goal; verified in metaworld 3.1.1's ``sawyer_xyz_env.py``, and the
   goal is not zeroed because MT1 is fully observable). Meta-World draws a new goal every episode, so a trajectory
   is stored as ``p_t - goal``: the demonstrations of one task then share one attractor, the origin, which is the
   sNODE's equilibrium (seed 3.4.2), and the learned field drives the hand to wherever the next goal is.
2. **Only successful episodes count** (Meta-World's ``info["success"]`` at some step); a failed one is dropped.
3. **Cut where the hand settles, not at success nor at the episode end.** Success fires at a tolerance (reach: the
   gripper within 5 cm of the goal) while the hand is still moving, so a demonstration cut there would end off its
   equilibrium; kept to the end of the episode, the ~60% of it the expert spends at rest would leave few points of
   the motion after resampling. The episode runs ``max_episode_steps`` steps (150: every default task has settled
   by then) and is cut at the first step from which the hand stays within ``settle_m`` (5 mm) of where it ends.
4. **Resampled to ``points`` (50) on a normalised time grid** ``linspace(0, 1, points)`` by linear interpolation in
   the step index: demonstrations of different lengths become one batch on one grid (what
   :func:`~modec.clfd.data.normalised_time` needs). ``Task.time`` keeps seconds, ``grid * steps * CONTROL_DT_S``,
   and each record keeps its length in env steps, so a driver can map env steps back onto the grid.
5. **Equilibrium offset.** The origin of each demonstration's states is its final point (``fit_preprocessing``), so
   the learned field leads to ``goal + offset`` with ``offset`` the mean final goal-relative position
   (:func:`equilibrium_offset`). For reach-v3 and reach-wall-v3 it is a few mm (the hand ends at the goal); a task
   whose expert stops the hand at a fixed offset from the goal (button-press-topdown-v3: 2.5 cm above the button's
   goal) is handled by the same offset. A task whose hand ends at no fixed place relative to the goal is refused:
   when a final point lies more than ``max_offset_spread_m`` (2 cm) from the mean, :func:`equilibrium_offset`
   raises ValueError naming it (push-v3 recorded for 500 steps: the expert wanders off after the push, its final
   hand positions spread over 20 cm; for 150 steps they stay 5.5 cm above the goal).
6. **Gripper.** The generator learns positions only; each record keeps the expert's mean gripper effort (the default
   tasks' experts hold one value throughout: reach 0.0, button-press-topdown 1.0), which a driver applies as is.

:data:`DEFAULT_TASKS` are reach-v3 then reach-wall-v3: tasks whose success depends on the hand alone reaching a
place fixed relative to the goal (both end at the goal: under 1.3 cm from it after 150 steps), and reach-wall's
expert lifts the hand over a wall, so the second task's trajectories differ in shape from the first's and the
continual regulariser has something to keep apart. Object tasks whose object starts somewhere else than a fixed
place relative to the goal (push-v3: the puck and the goal are drawn independently) pass the offset check at 150
steps but cannot be reproduced by a goal-relative hand trajectory, which never sees the object: they are not
defaults.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from modec.clfd.data import Preprocessing, Task
from modec.envs import MultiTaskEnv
from modec.wire.models import Demonstration

__all__ = [
    "CONTROL_DT_S",
    "DATASET",
    "DEFAULT_TASKS",
    "DemoConfig",
    "DemoRecord",
    "GOAL",
    "HAND",
    "equilibrium_offset",
    "from_message",
    "record_demonstrations",
    "record_episode",
    "resample",
    "settle_index",
    "to_message",
    "to_task",
]

DATASET = "metaworld"
HAND = slice(0, 3)  # obs[0:3]: the end-effector position (module docstring, 1)
GOAL = slice(36, 39)  # obs[36:39]: the goal position
CONTROL_DT_S = 0.0125  # Meta-World's env dt: frame_skip 5 x MuJoCo timestep 2.5 ms (80 Hz control)
DEFAULT_TASKS: tuple[str, ...] = ("reach-v3", "reach-wall-v3")

Array = NDArray[np.float64]


@dataclass(frozen=True)
class DemoConfig:
    """How demonstrations are recorded (module docstring, choices 3-5)."""

    points: int = 50  # points of the normalised time grid each demonstration is resampled to
    max_episode_steps: int = 150  # steps each expert episode runs (Meta-World allows up to 500)
    settle_m: float = 0.005  # a demonstration ends where the hand stays within this of its final position
    max_offset_spread_m: float = 0.02  # refuse a task whose demonstrations end farther than this from their mean
    max_attempts_factor: int = 3  # episodes tried per demonstration wanted, before giving up on a task

    def __post_init__(self) -> None:
        if self.points < 2:
            raise ValueError(f"points must be at least 2, got {self.points}")
        if not 2 <= self.max_episode_steps <= 500:
            raise ValueError(
                f"max_episode_steps must be in [2, 500] (Meta-World's limit), got {self.max_episode_steps}"
            )
        if not self.settle_m > 0 or not self.max_offset_spread_m > 0:
            raise ValueError(
                f"settle_m and max_offset_spread_m must be positive, got {self.settle_m}, {self.max_offset_spread_m}"
            )
        if self.max_attempts_factor < 1:
            raise ValueError(f"max_attempts_factor must be at least 1, got {self.max_attempts_factor}")


@dataclass(frozen=True, eq=False)
class DemoRecord:
    """One successful expert episode of one task, cut and resampled (module docstring).

    Attributes:
        task: the Meta-World task name.
        positions: (points, 3) float64, hand minus goal, metres, on :attr:`time`.
        time: (points,) float64, the normalised grid ``linspace(0, 1, points)``.
        goal: (3,) float64, the episode's goal in the world frame.
        steps: env steps the demonstration spans (the cut index; the grid's 1 is this step).
        success_step: the first env step (1-based) at which Meta-World reported success.
        gripper: the expert's mean gripper effort over the kept steps, in [-1, 1].
    """

    task: str
    positions: Array
    time: Array
    goal: Array
    steps: int
    success_step: int
    gripper: float


def settle_index(positions: Array, settle_m: float) -> int:
    """The first index from which every position stays within ``settle_m`` of the last one (0 if all do)."""
    far = np.nonzero(np.linalg.norm(positions - positions[-1], axis=-1) >= settle_m)[0]
    return int(far[-1] + 1) if far.size else 0


def resample(positions: Array, points: int) -> tuple[Array, Array]:
    """``positions`` (n + 1, d), one per env step, linearly interpolated to ``points`` points on [0, 1].

    Returns (resampled (points, d), grid (points,)); step i of the input sits at i / n, so both ends are kept exactly.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[0] < 2:
        raise ValueError(f"resample needs (steps >= 2, d) positions, got shape {positions.shape}")
    if points < 2:
        raise ValueError(f"points must be at least 2, got {points}")
    source = np.linspace(0.0, 1.0, positions.shape[0])
    grid = np.linspace(0.0, 1.0, points)
    out = np.stack([np.interp(grid, source, positions[:, k]) for k in range(positions.shape[1])], axis=-1)
    return out, grid


def record_episode(env: MultiTaskEnv, config: DemoConfig) -> DemoRecord | None:
    """Play one expert episode of ``env``'s next task; its :class:`DemoRecord`, or None if it never succeeded.

    ``env`` must run its episodes for at least ``config.max_episode_steps`` steps.
    """
    obs = env.reset()
    goal = obs[GOAL].astype(np.float64)
    hands = [obs[HAND].astype(np.float64)]
    grippers: list[float] = []
    success_step = 0
    for step in range(1, config.max_episode_steps + 1):
        action = env.expert_action(obs)
        result = env.step(action)
        obs = result.next_obs
        hands.append(obs[HAND].astype(np.float64))
        grippers.append(float(action[3]))
        if result.success and not success_step:
            success_step = step
        if result.terminated or result.truncated:
            break
    if not success_step:
        return None
    trajectory = np.asarray(hands)
    cut = max(settle_index(trajectory, config.settle_m), 1)  # at least one step of motion
    positions, grid = resample(trajectory[: cut + 1] - goal, config.points)
    gripper = float(np.clip(np.mean(grippers[:cut]), -1.0, 1.0))
    return DemoRecord(env.task_name, positions, grid, goal, cut, success_step, gripper)


def record_demonstrations(
    task_names: Sequence[str],
    task_id: int,
    count: int,
    seed: int,
    config: DemoConfig | None = None,
    *,
    on_record: Callable[[DemoRecord], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> tuple[list[DemoRecord], dict[str, int]]:
    """``count`` successful demonstrations of ``task_names[task_id]``, and the counts of episodes not kept.

    One :class:`~modec.envs.MultiTaskEnv` over ``task_names`` (so task ids match the caller's task set), seeded
    with ``seed``: the goals are a pure function of (seed, task id). An episode whose goal an earlier demonstration
    already had is skipped (``repeated_goals``): Meta-World's MT1 draws goals from 50 fixed variations with
    replacement (with seed 0, task id 0 draws the same one for its second and third episodes), and a copy of a
    demonstration adds nothing. ``on_record`` is called with each demonstration as it is kept (a streaming
    actor publishes it there); ``should_stop`` is asked before every episode and ends the recording early. Raises
    ValueError when fewer than ``count`` are kept within ``count x config.max_attempts_factor`` episodes.
    """
    config = config or DemoConfig()
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    records: list[DemoRecord] = []
    dropped = {"failed": 0, "repeated_goals": 0}
    attempts = count * config.max_attempts_factor
    # Meta-World's experts as they are: they bring the hand to the goal, the attractor every demonstration shares
    # (point 1); the fingertip-aimed reach experts of modec.envs.TCP_AIMED_TASKS would settle 4.5 cm above it
    with MultiTaskEnv(
        task_names, [task_id], seed=seed, max_episode_steps=config.max_episode_steps, aim_fingertips=False
    ) as env:
        for _ in range(attempts):
            if should_stop is not None and should_stop():
                return records, dropped
            record = record_episode(env, config)
            if record is None:
                dropped["failed"] += 1
                continue
            if any(np.array_equal(record.goal, r.goal) for r in records):
                dropped["repeated_goals"] += 1
                continue
            records.append(record)
            if on_record is not None:
                on_record(record)
            if len(records) == count:
                return records, dropped
    raise ValueError(
        f"{task_names[task_id]}: {len(records)} demonstrations kept of {attempts} expert episodes of "
        f"{config.max_episode_steps} steps ({dropped['failed']} failed, {dropped['repeated_goals']} repeated a "
        f"goal), fewer than the {count} asked for"
    )


def to_task(records: Sequence[DemoRecord]) -> Task:
    """One task's records as a :class:`~modec.clfd.data.Task` (dataset ``"metaworld"``, quaternions None).

    ``time`` is in seconds (``grid x steps x CONTROL_DT_S``, so the normalised grids agree exactly); ``steps`` are
    the resampled point indices 0..points-1 (resampling keeps no env step), ``stride`` 1, ``demos`` 0..n-1 in order.
    Raises ValueError for no records, records of several tasks or of different grids, or non-finite positions.
    """
    if not records:
        raise ValueError("to_task needs at least one demonstration")
    names = {r.task for r in records}
    if len(names) != 1:
        raise ValueError(f"demonstrations of one task expected, got {sorted(names)}")
    grid = records[0].time
    for r in records:
        if r.positions.shape != (grid.size, 3) or r.time.shape != grid.shape or not np.allclose(r.time, grid):
            raise ValueError(f"demonstrations of {r.task} must share one {grid.size}-point grid and be (T, 3)")
        if not np.all(np.isfinite(r.positions)) or r.steps < 1:
            raise ValueError(f"a demonstration of {r.task} holds non-finite positions or spans {r.steps} steps")
    positions = np.stack([r.positions for r in records])
    time = np.stack([grid * r.steps * CONTROL_DT_S for r in records])
    steps = np.arange(grid.size, dtype=np.int64)
    return Task(records[0].task, DATASET, positions, None, time, steps, tuple(range(len(records))), 1)


def equilibrium_offset(prep: Preprocessing, max_spread_m: float = DemoConfig.max_offset_spread_m) -> Array:
    """Where the learned field leads the hand, relative to the goal: the mean of the demonstrations' final points.

    ``prep`` is the task's fitted :class:`~modec.clfd.data.Preprocessing` of goal-relative positions (its
    ``goal_position`` rows are each demonstration's final point). Raises ValueError when a final point lies more
    than ``max_spread_m`` from the mean: the expert's hand then ends at no fixed place relative to the goal, and no
    single equilibrium reproduces the task (module docstring, choice 5).
    """
    finals = np.asarray(prep.goal_position, dtype=np.float64)
    if finals.ndim != 2 or finals.shape[1] != 3 or finals.shape[0] < 1:
        raise ValueError(f"expected (demos, 3) final positions, got shape {finals.shape}")
    offset = finals.mean(axis=0)
    spread = float(np.max(np.linalg.norm(finals - offset, axis=-1)))
    if spread > max_spread_m:
        raise ValueError(
            f"the demonstrations end up to {spread * 100:.1f} cm from their mean final point (allowed "
            f"{max_spread_m * 100:.1f} cm): the expert's hand ends at no fixed offset from the goal, so a "
            "goal-relative attractor cannot reproduce this task"
        )
    return offset


def to_message(record: DemoRecord, actor_id: str, incarnation: str, seq: int) -> Demonstration:
    """The wire form of ``record`` (float32 arrays), demonstration ``seq`` of one actor incarnation."""
    return Demonstration(
        actor_id=actor_id,
        incarnation=incarnation,
        task=record.task,
        seq=seq,
        positions=record.positions.astype(np.float32),
        time=record.time.astype(np.float32),
        goal=record.goal.astype(np.float32),
        steps=record.steps,
        success_step=record.success_step,
        gripper=record.gripper,
    )


def from_message(message: Demonstration) -> DemoRecord:
    """A received :class:`~modec.wire.models.Demonstration` as a :class:`DemoRecord` (float64 arrays)."""
    return DemoRecord(
        task=message.task,
        positions=message.positions.astype(np.float64),
        time=message.time.astype(np.float64),
        goal=message.goal.astype(np.float64),
        steps=message.steps,
        success_step=message.success_step,
        gripper=message.gripper,
    )
