"""Tests for modec.envs against real Meta-World 3.1.1 (no mocks; each task env takes ~0.8 s)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from modec.envs import (
    EVAL_SEED_BASE,
    MT10,
    MT50,
    N_VARIATIONS,
    SEED_TASKS,
    STATE_DIM,
    TCP_BELOW_HAND,
    TRAINING_EVAL_SEED,
    MultiTaskEnv,
    StepResult,
    _task_select,
    assign_tasks,
    eval_env_seed,
    resolve_tasks,
    sample_goals,
    task_seed,
)
from modec.errors import ConfigError, ModecError
from modec.stats import mean_over_cells

REACH = SEED_TASKS.index("reach-v3")
DRAWER_CLOSE = SEED_TASKS.index("drawer-close-v3")
HANDLE_PRESS = SEED_TASKS.index("handle-press-v3")
GOAL = slice(36, 39)  # goal position inside the 39-dim state


def _actions(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 4)).astype(np.float32)


# --- task sets -------------------------------------------------------------------------------


def test_named_sets() -> None:
    assert resolve_tasks("seed10") == SEED_TASKS == resolve_tasks()
    assert resolve_tasks(" SEED10 ") == SEED_TASKS
    assert len(SEED_TASKS) == 10 and all(t.endswith("-v3") for t in SEED_TASKS)
    assert MT10 == (
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "door-open-v3",
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "peg-insert-side-v3",
        "window-open-v3",
        "window-close-v3",
    )
    assert resolve_tasks("MT10") == MT10 and resolve_tasks("mt50") == MT50
    assert len(MT50) == len(set(MT50)) == 50
    assert set(SEED_TASKS) <= set(MT50) and set(MT10) <= set(MT50)


def test_comma_list_keeps_order_and_accepts_missing_suffix() -> None:
    assert resolve_tasks("reach, push-v3,Door-Open") == ("reach-v3", "push-v3", "door-open-v3")
    assert resolve_tasks("reach-wall") == ("reach-wall-v3",)


@pytest.mark.parametrize("spec", ["reach,nope", "mt11", "reach,,push", "reach-v2", "", "  "])
def test_unknown_or_empty_names_are_rejected(spec: str) -> None:
    with pytest.raises(ConfigError) as err:
        resolve_tasks(spec)
    if spec.strip():
        assert "seed10" in str(err.value) and "button-press" in str(err.value)
    if "nope" in spec:
        assert "'nope'" in str(err.value)


def test_duplicates_are_rejected() -> None:
    with pytest.raises(ConfigError, match="reach-v3"):
        resolve_tasks("reach,push,reach-v3")


def test_assign_tasks_partition() -> None:
    tasks = [f"t{i}" for i in range(10)]
    assert assign_tasks(tasks, 1, 0, "partition") == tuple(range(10))
    assert assign_tasks(tasks, 3, 0, "partition") == (0, 3, 6, 9)
    assert assign_tasks(tasks, 3, 2, "partition") == (2, 5, 8)
    # every task is covered exactly once when actors <= tasks
    assert sorted(i for a in range(4) for i in assign_tasks(tasks, 4, a, "partition")) == list(range(10))
    # more actors than tasks: one task each, wrapping
    assert [assign_tasks(tasks[:3], 5, a, "partition") for a in range(5)] == [(0,), (1,), (2,), (0,), (1,)]


def test_by_default_every_actor_runs_every_task_from_its_own_start() -> None:
    tasks = [f"t{i}" for i in range(10)]
    orders = [assign_tasks(tasks, 3, a) for a in range(3)]
    assert orders == [tuple(range(10)), (3, 4, 5, 6, 7, 8, 9, 0, 1, 2), (6, 7, 8, 9, 0, 1, 2, 3, 4, 5)]
    assert assign_tasks(tasks[:2], 3, 2) == (1, 0)
    with pytest.raises(ConfigError, match="choose all or partition"):
        assign_tasks(tasks, 1, 0, "half")


@pytest.mark.parametrize(("n_actors", "index"), [(3, 3), (3, -1), (0, 0)])
def test_assign_tasks_rejects_bad_index(n_actors: int, index: int) -> None:
    with pytest.raises(ConfigError):
        assign_tasks(SEED_TASKS, n_actors, index)


def test_assign_tasks_rejects_empty_set() -> None:
    with pytest.raises(ConfigError):
        assign_tasks((), 1, 0)


def test_module_import_does_not_load_metaworld() -> None:
    code = "import sys, modec.envs; assert 'metaworld' not in sys.modules, 'metaworld loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)


# --- construction ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_episode_steps": 0},
        {"max_episode_steps": -5},
        {"max_episode_steps": 501},
        {"max_episode_steps": 2.5},
        {"seed": -1},
        {"task_ids": ()},
        {"task_ids": (10,)},
        {"task_ids": (1, 1)},
        {"task_names": ("reach-v3", "reach-v3")},
        {"task_names": ("reach",)},
        {"cut_after_success": -1},
    ],
)
def test_bad_settings_raise_config_error(kwargs: dict) -> None:
    args = {"task_names": SEED_TASKS, "task_ids": (0,), "seed": 0} | kwargs
    with pytest.raises(ConfigError):
        MultiTaskEnv(**args)


# --- episodes --------------------------------------------------------------------------------


def test_obs_onehot_and_round_robin() -> None:
    with MultiTaskEnv(SEED_TASKS, (HANDLE_PRESS, REACH), seed=7) as env:
        assert (env.obs_dim, env.action_dim, env.n_tasks_total) == (49, 4, 10)
        with pytest.raises(ModecError):
            _ = env.task_id  # no episode yet
        seen, goals = [], {}
        for _ in range(5):
            obs = env.reset()
            assert obs.shape == (49,) and obs.dtype == np.float32 and np.isfinite(obs).all()
            onehot = np.zeros(10, dtype=np.float32)
            onehot[env.task_id] = 1.0
            np.testing.assert_array_equal(obs[39:], onehot)
            assert env.task_name == SEED_TASKS[env.task_id]
            seen.append(env.task_id)
            goals.setdefault(env.task_id, []).append(obs[GOAL].copy())
            step = env.step(_actions(1)[0])
            assert isinstance(step, StepResult)
            assert step.next_obs.shape == (49,) and step.next_obs.dtype == np.float32
            np.testing.assert_array_equal(step.next_obs[39:], onehot)
            assert type(step.reward) is float and type(step.success) is bool
        assert seen == [HANDLE_PRESS, REACH, HANDLE_PRESS, REACH, HANDLE_PRESS]
        # task variations: the reach goal moves between episodes
        assert not np.allclose(goals[REACH][0], goals[REACH][1])


def test_reproducible_given_seed() -> None:
    def rollout(env: MultiTaskEnv) -> tuple[list[np.ndarray], list[float]]:
        firsts, rewards = [], []
        for episode in range(3):  # reach, drawer-close (np.float32 rewards), reach again
            firsts.append(env.reset())
            for a in _actions(25, seed=episode):
                rewards.append(env.step(a).reward)
        return firsts, rewards

    with (
        MultiTaskEnv(SEED_TASKS, (REACH, DRAWER_CLOSE), seed=3) as a,
        MultiTaskEnv(SEED_TASKS, (REACH, DRAWER_CLOSE), seed=3) as b,
    ):
        firsts_a, rewards_a = rollout(a)
        firsts_b, rewards_b = rollout(b)
    for x, y in zip(firsts_a, firsts_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert rewards_a == rewards_b
    assert all(type(r) is float for r in rewards_a) and len(set(rewards_a)) > 10

    # a task's seed depends on (seed, task id) only, not on the other tasks of the env
    with MultiTaskEnv(SEED_TASKS, (REACH,), seed=3) as same:
        np.testing.assert_array_equal(same.reset(), firsts_a[0])
    with MultiTaskEnv(SEED_TASKS, (REACH,), seed=4) as other:
        assert not np.allclose(other.reset()[GOAL], firsts_a[0][GOAL])


def test_envs_built_in_the_background_are_the_ones_built_in_line() -> None:
    """build_all(background=True) (issue 24: the actor's first step after one task's build, not
    ten): the builds never overlap, so the goals and rewards are the same as built in line."""

    def rollout(env: MultiTaskEnv) -> tuple[list[np.ndarray], list[float]]:
        firsts, rewards = [], []
        for episode in range(4):  # every task once, in episode order, then the first again
            firsts.append(env.reset())
            for a in _actions(10, seed=episode):
                rewards.append(env.step(a).reward)
        return firsts, rewards

    tasks = (REACH, DRAWER_CLOSE, 0)
    ids = tuple(dict.fromkeys(tasks))
    with MultiTaskEnv(SEED_TASKS, ids, seed=5) as inline, MultiTaskEnv(SEED_TASKS, ids, seed=5) as background:
        inline.build_all()
        background.build_all(background=True)
        firsts_a, rewards_a = rollout(inline)
        firsts_b, rewards_b = rollout(background)
        assert background._builder is not None
    assert not background._builder.is_alive()  # close() waits for the build in hand, then it stops
    for x, y in zip(firsts_a, firsts_b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert rewards_a == rewards_b


def test_envs_building_at_once_in_one_process_draw_the_goals_each_draws_alone() -> None:
    """Meta-World draws a task's 50 goals from NumPy's global generator, which is one per process:
    two envs building at once (an evaluator's next env while the last one's builder runs, services
    in one test process) and a bootstrap beside them must not interleave their draws (CI saw
    "Only generated 3 unique goals, not 50" in a builder thread; a quieter overlap gives other goals)."""
    ids = (REACH, DRAWER_CLOSE)

    def variations(env: MultiTaskEnv) -> dict[int, list[bytes]]:
        return {t: [task.data for task in _task_select(env._envs[t]).tasks] for t in ids}

    alone = {}
    for seed in (5, 6):
        with MultiTaskEnv(SEED_TASKS, ids, seed=seed) as env:
            env.build_all()
            alone[seed] = variations(env)
    envs = {seed: MultiTaskEnv(SEED_TASKS, ids, seed=seed) for seed in (5, 6)}
    try:
        for env in envs.values():
            env.build_all(background=True)
        while any(env._builder is not None and env._builder.is_alive() for env in envs.values()):
            mean_over_cells([[1, 0, 1], [0, 1]], reps=200)  # seeds the global generator too
        for seed, env in envs.items():
            assert sorted(env._envs) == sorted(ids)  # no build failed
            assert variations(env) == alone[seed]
    finally:
        for env in envs.values():
            env.close()


def test_truncation_and_step_misuse() -> None:
    with MultiTaskEnv(SEED_TASKS, (REACH,), seed=0, max_episode_steps=20) as env:
        with pytest.raises(ModecError):
            env.step(np.zeros(4, dtype=np.float32))  # before reset
        env.reset()
        flags = [env.step(a).truncated for a in _actions(20)]
        assert flags == [False] * 19 + [True]
        with pytest.raises(ModecError):
            env.step(np.zeros(4, dtype=np.float32))  # after truncation, without reset
        env.reset()
        with pytest.raises(ModecError):
            env.step(np.zeros(3, dtype=np.float32))
        with pytest.raises(ModecError):
            env.step(np.array([0.0, np.nan, 0.0, 0.0]))
        # out-of-range actions are clipped, not rejected
        assert np.isfinite(env.step(np.full(4, 7.0)).next_obs).all()
    with pytest.raises(ModecError):
        env.reset()  # closed


def test_expert_solves_reach() -> None:
    with MultiTaskEnv(SEED_TASKS, (REACH,), seed=0, max_episode_steps=200) as env:
        obs = env.reset()
        for _ in range(200):
            action = env.expert_action(obs)
            assert action.shape == (4,) and action.dtype == np.float32
            step = env.step(action)
            if step.success:
                break
            obs = step.next_obs
        assert step.success


@pytest.mark.parametrize("task", ["reach-v3", "reach-wall-v3"])
def test_the_reach_experts_bring_the_fingertips_to_the_goal_not_the_hand(task: str) -> None:
    """Success is the fingertips within 5 cm of the goal; Meta-World's policy puts the hand there,
    4.5 cm above the fingertips. Ours (TCP_AIMED_TASKS) ends with the fingertips on the goal."""
    from metaworld.policies import ENV_POLICY_MAP

    task_id = SEED_TASKS.index(task)
    for goal in range(3):
        ends = {}
        for who in ("ours", "metaworld"):
            with MultiTaskEnv(SEED_TASKS, (task_id,), seed=eval_env_seed(0, 0), goals={task_id: (goal,)}) as env:
                obs, raw = env.reset(), env._env(task_id).unwrapped
                policy = ENV_POLICY_MAP[task]()
                for _ in range(150):
                    action = env.expert_action(obs) if who == "ours" else policy.get_action(obs[:STATE_DIM])
                    obs = env.step(np.clip(action, -1, 1)).next_obs
                ends[who] = float(np.linalg.norm(raw.tcp_center - raw._target_pos))
                assert np.allclose(raw.tcp_center - obs[:3], (0, 0, -TCP_BELOW_HAND), atol=0.007)
        assert ends["ours"] < 0.015 and 0.035 < ends["metaworld"] < 0.05, ends


# --- evaluation goals --------------------------------------------------------------------------


def test_the_goal_sampler_gives_distinct_goals_by_seed() -> None:
    ids = list(range(10))
    goals = sample_goals(run_seed=3, eval_seed=0, task_ids=ids, n=10)
    assert list(goals) == ids
    for indices in goals.values():
        assert len(indices) == len(set(indices)) == 10 and all(0 <= i < N_VARIATIONS for i in indices)
    assert sample_goals(3, 0, ids, 10) == goals  # one seed: the same goals
    assert sample_goals(3, 1, ids, 10) != goals  # another evaluation seed: others
    assert sample_goals(4, 0, ids, 10) != goals  # another run: others
    assert len({goals[t] for t in ids}) == 10  # tasks are drawn apart too
    assert sorted(sample_goals(3, 0, [2], 50)[2]) == list(range(50))  # at most all 50, each once
    for bad in (0, 51):
        with pytest.raises(ConfigError, match="goals per task"):
            sample_goals(3, 0, ids, bad)
    with pytest.raises(ConfigError, match="eval_seed"):
        sample_goals(3, -1, ids, 3)


def test_evaluation_env_seeds_are_apart_from_every_training_actors() -> None:
    assert eval_env_seed(0, 0) == EVAL_SEED_BASE and eval_env_seed(0, 1) == EVAL_SEED_BASE + 1
    seeds = {eval_env_seed(run, e) for run in range(3) for e in (0, 1, 2, TRAINING_EVAL_SEED)}
    assert len(seeds) == 12  # one per (run seed, evaluation seed)
    # training actors seed their env with seed x 1000 + actor index: below the base for any run seed < 10**9
    assert (10**9 - 1) * 1000 + 999 < EVAL_SEED_BASE <= min(seeds)
    with pytest.raises(ConfigError):
        eval_env_seed(0, TRAINING_EVAL_SEED + 1)


def test_the_env_runs_the_chosen_variation_in_order() -> None:
    """Each episode's goal is the scheduled variation of Meta-World's own 50, read back from the env."""
    import pickle

    import gymnasium as gym

    seed = eval_env_seed(1, 0)
    schedule = {REACH: (7, 42, 7)}
    # the task list of the same Meta-World seed, built apart (Task objects are local: unpickling them is safe)
    reference = gym.make("Meta-World/MT1", env_name="reach-v3", seed=task_seed(seed, REACH), disable_env_checker=True)
    inner = reference
    while not hasattr(inner, "tasks"):
        inner = inner.env
    rand_vecs = {i: pickle.loads(inner.tasks[i].data)["rand_vec"] for i in (7, 42)}
    reference.close()
    assert not np.allclose(rand_vecs[7], rand_vecs[42])
    with MultiTaskEnv(SEED_TASKS, (REACH, HANDLE_PRESS), seed=seed, goals=schedule, max_episode_steps=5) as env:
        seen = []
        for _ in range(6):
            obs = env.reset()
            goal = env.goal
            np.testing.assert_allclose(goal.position, obs[GOAL], atol=1e-6)  # the state carries the goal
            if env.task_id == REACH:
                np.testing.assert_allclose(goal.rand_vec, rand_vecs[goal.variation])
                np.testing.assert_allclose(goal.position, rand_vecs[goal.variation][3:])  # reach: [hand, goal]
                seen.append(goal.variation)
            else:
                assert goal.variation is None  # not scheduled: Meta-World's own random choice
        assert seen == [7, 42, 7]  # in order, wrapping
        first = env.goal.as_dict()
        assert set(first) == {"task", "variation", "goal", "rand_vec"} and len(first["goal"]) == 3
        env.rewind()  # as a fresh env: the first task's first goal again
        env.reset()
        assert env.task_id == REACH and env.goal.variation == 7
    with pytest.raises(ConfigError, match="goals"):
        MultiTaskEnv(SEED_TASKS, (REACH,), seed=0, goals={HANDLE_PRESS: (1,)})
    with pytest.raises(ConfigError, match="goals"):
        MultiTaskEnv(SEED_TASKS, (REACH,), seed=0, goals={REACH: (50,)})


def test_an_evaluation_episode_can_end_at_its_first_success() -> None:
    with MultiTaskEnv(SEED_TASKS, (REACH,), seed=eval_env_seed(0, 0), goals={REACH: (3,)}, end_on_success=True) as env:
        obs, steps = env.reset(), 0
        while True:
            step = env.step(env.expert_action(obs))
            steps += 1
            if step.terminated or step.truncated:
                break
            obs = step.next_obs
        assert step.success and step.terminated and steps < env.max_episode_steps


def test_a_training_episode_is_cut_n_steps_after_its_first_success_as_a_truncation() -> None:
    def lengths(cut: int | None) -> tuple[int, int | None, bool, bool]:
        with MultiTaskEnv(
            SEED_TASKS, (REACH,), seed=eval_env_seed(0, 0), goals={REACH: (3,)}, cut_after_success=cut
        ) as env:
            obs, steps, first = env.reset(), 0, None
            while True:
                step = env.step(env.expert_action(obs))
                steps += 1
                first = steps if first is None and step.success else first
                if step.terminated or step.truncated:
                    return steps, first, step.terminated, step.truncated
                obs = step.next_obs

    steps, first, terminated, truncated = lengths(7)
    assert first is not None and steps == first + 7 and truncated and not terminated
    assert lengths(None)[0] == 500  # the seed's protocol: the whole episode
    assert lengths(0)[0] == first  # cut at the first success itself
