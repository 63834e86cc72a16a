"""Meta-World task sets and a round-robin multi-task environment for actors.

Task names are the Meta-World 3.1.1 ``-v3`` names. Importing this module is cheap: Meta-World
(and with it MuJoCo and gymnasium) is imported only when a name list from it (``MT10``, ``MT50``)
or an environment is first needed.

Seeding (measured on metaworld 3.1.1, see the tests): the raw env ignores ``reset(seed=...)``.
``gym.make("Meta-World/MT1", env_name=..., seed=s)`` draws the task's 50 goal variations from
``np.random.seed(s)`` (restoring the global state afterwards) and picks one of them, with
replacement, at every reset from the env's own generator, also seeded with ``s``. So the goal
sequence over episodes is a pure function of ``s``.

Evaluation chooses its goals instead (:func:`sample_goals`, ``MultiTaskEnv(goals=...)``): for each
task, distinct indices into those 50 variations, drawn by the run's seed and the evaluation seed,
on an env whose Meta-World seeds (:func:`eval_env_seed`) no training actor uses.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from modec import global_rng
from modec.errors import ConfigError, ModecError

__all__ = [
    "EVAL_SEED_BASE",
    "MT10",
    "MT50",
    "N_VARIATIONS",
    "SEED_TASKS",
    "STATE_DIM",
    "TRAINING_EVAL_SEED",
    "Goal",
    "MultiTaskEnv",
    "StepResult",
    "assign_tasks",
    "eval_env_seed",
    "resolve_tasks",
    "sample_goals",
]

logger = logging.getLogger(__name__)

# Software rendering needs a GL platform chosen before MuJoCo makes its first context (STACK.md).
os.environ.setdefault("MUJOCO_GL", "egl")

STATE_DIM = 39
"""Size of Meta-World's state observation (before our one-hot is appended)."""
ACTION_DIM = 4
"""Size of Meta-World's action (xyz hand delta + gripper effort), each in [-1, 1]."""
META_WORLD_MAX_STEPS = 500

TCP_AIMED_TASKS = frozenset({"reach-v3", "reach-wall-v3"})
"""Tasks whose success is the fingertips' centre (``tcp_center``) within 5 cm of the goal while
Meta-World's scripted policy moves the hand (the state's first three numbers) onto the goal. The
fingertips sit :data:`TCP_BELOW_HAND` below the hand, so the expert's hand ends 4.5 cm from
success's centre, 0.5 cm inside the radius, and a policy that imitates it to within a centimetre
hovers just outside (measured: reach-v3 episodes that ended with the hand 0.9 to 3 cm from the
goal and the fingertips 5.2 to 7.2 cm from it). Their expert is asked with the goal raised by that
offset, so that the fingertips, not the hand, go to the goal and success has its whole radius."""

TCP_BELOW_HAND = 0.045
"""How far the fingertips' centre is below the hand (m), the same open or closed (measured on
reach-v3: ``tcp_center - hand`` = (0.000 +- 0.006, 0.000 +- 0.006, -0.045))."""
"""Meta-World's own episode length; its raw env refuses to step past it."""

SEED_TASKS: tuple[str, ...] = (
    "button-press-v3",
    "door-lock-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "faucet-open-v3",
    "faucet-close-v3",
    "reach-v3",
    "reach-wall-v3",
    "window-close-v3",
    "handle-press-v3",
)
"""The seed paper's ten tasks (the default set); not the official MT10."""

# Filled lazily from metaworld by the module ``__getattr__`` below (importing it costs ~0.5 s).
MT10: tuple[str, ...]
"""The official MT10, in Meta-World's order (``metaworld.env_dict.MT10_V3``)."""
MT50: tuple[str, ...]
"""The official MT50, in Meta-World's order (``metaworld.env_dict.MT50_V3``)."""


@functools.cache
def _metaworld_lists() -> dict[str, tuple[str, ...]]:
    from metaworld import env_dict

    return {"MT10": tuple(env_dict.MT10_V3), "MT50": tuple(env_dict.MT50_V3)}


def __getattr__(name: str) -> tuple[str, ...]:
    if name in ("MT10", "MT50"):
        return _metaworld_lists()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_NAMED_SETS = ("seed10", "mt10", "mt50")


def resolve_tasks(spec: str = "seed10") -> tuple[str, ...]:
    """Turn a task-set setting into a tuple of distinct ``-v3`` task names (order = task ids).

    ``spec`` is ``seed10`` (the default, :data:`SEED_TASKS`), ``mt10`` or ``mt50``, in any case,
    or a comma-separated list of Meta-World task names, each with or without the ``-v3`` suffix
    (order kept). Raises :class:`ConfigError` for an empty spec, an unknown name (the message
    names it and lists what is accepted) or a task named twice.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(f"task set spec must be a non-empty string, got {spec!r}")
    key = spec.strip().lower()
    if key == "seed10":
        return SEED_TASKS
    if key in ("mt10", "mt50"):
        return _metaworld_lists()[key.upper()]
    known = _metaworld_lists()["MT50"]
    names: list[str] = []
    for raw in key.split(","):
        item = raw.strip()
        name = item if item.endswith("-v3") else f"{item}-v3"
        if not item or name not in known:
            accepted = ", ".join(n.removesuffix("-v3") for n in known)
            raise ConfigError(
                f"unknown task {raw.strip()!r} in task set {spec!r}; accepted: one of "
                f"{', '.join(_NAMED_SETS)}, or a comma-separated list of Meta-World tasks "
                f"(with or without -v3): {accepted}"
            )
        if name in names:
            raise ConfigError(f"task {name!r} appears more than once in task set {spec!r}")
        names.append(name)
    return tuple(names)


def assign_tasks(tasks: Sequence[str], n_actors: int, index: int, split: str = "all") -> tuple[int, ...]:
    """Task ids (indices into ``tasks``) that actor ``index`` of ``n_actors`` runs, in visiting order.

    ``split="all"`` (training's default): every actor runs every task, starting ``index x
    len(tasks) / n_actors`` tasks on, so every task is collected on every device and the actors
    start on different tasks. ``split="partition"``: the ids of ``tasks[index::n_actors]`` (each
    task on one actor; with more actors than tasks every actor still gets one task,
    ``index % len(tasks)``). Raises :class:`ConfigError` if ``tasks`` is empty, ``n_actors < 1``,
    ``index`` is not in ``[0, n_actors)`` or ``split`` is neither.
    """
    if len(tasks) == 0:
        raise ConfigError("task set is empty; cannot assign tasks to actors")
    if n_actors < 1:
        raise ConfigError(f"n_actors must be >= 1, got {n_actors}")
    if not 0 <= index < n_actors:
        raise ConfigError(f"actor index must be in [0, {n_actors}), got {index}")
    if split == "all":
        start = index * len(tasks) // n_actors
        return tuple((start + i) % len(tasks) for i in range(len(tasks)))
    if split != "partition":
        raise ConfigError(f"task split {split!r}: choose all or partition")
    if index < len(tasks):
        return tuple(range(index, len(tasks), n_actors))
    return (index % len(tasks),)


def task_seed(seed: int, task_id: int) -> int:
    """The seed given to Meta-World for task ``task_id``: a 32-bit mix of ``(seed, task_id)``."""
    return int(np.random.SeedSequence([seed, task_id]).generate_state(1, np.uint32)[0])


# --- evaluation goals --------------------------------------------------------------------------

N_VARIATIONS = 50
"""Task variations (goals) Meta-World's MT1 draws per task (``metaworld._N_GOALS``)."""

EVAL_SEEDS_PER_RUN = 1 << 20
"""Evaluation seeds of one run: 0 to 2**20 - 1 (``modec eval --seeds N`` uses 0 to N - 1)."""

TRAINING_EVAL_SEED = EVAL_SEEDS_PER_RUN - 1
"""The evaluation seed of the evaluator during training: the last one, which ``modec eval`` never
reaches, so the goals the best checkpoint is chosen on are not the ones it is then evaluated on."""

EVAL_SEED_BASE = 1 << 40
"""Every evaluation env's seed is at least this. A training actor's env seed is ``seed x 1000 +
actor_index`` (``services.actor.service``), below 2**40 for every run seed under 10**9, so no
training actor's env (and so none of its Meta-World seeds, :func:`task_seed` of it) is an
evaluation one's."""


def eval_env_seed(run_seed: int, eval_seed: int) -> int:
    """The ``MultiTaskEnv`` seed of evaluation seed ``eval_seed`` of the run seeded ``run_seed``.

    ``EVAL_SEED_BASE + run_seed x 2**20 + eval_seed``: one per (run seed, evaluation seed), each
    apart from every training actor's (see :data:`EVAL_SEED_BASE`). Through :func:`task_seed` it
    fixes each task's 50 variations, among which :func:`sample_goals` picks.
    """
    for name, value in (("run_seed", run_seed), ("eval_seed", eval_seed)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
            raise ConfigError(f"{name} must be a non-negative int, got {value!r}")
    if eval_seed >= EVAL_SEEDS_PER_RUN:
        raise ConfigError(f"eval_seed must be below {EVAL_SEEDS_PER_RUN}, got {eval_seed}")
    return EVAL_SEED_BASE + int(run_seed) * EVAL_SEEDS_PER_RUN + int(eval_seed)


def sample_goals(run_seed: int, eval_seed: int, task_ids: Sequence[int], n: int) -> dict[int, tuple[int, ...]]:
    """``n`` distinct variation indices (of ``0 .. 49``) for every task id, the goals an evaluation runs.

    A pure function: each task's indices come from a numpy Generator seeded by ``(run_seed,
    eval_seed, task_id)``, so one seed gives the same goals every time, and two evaluation seeds,
    or two runs, give different ones. Raises :class:`ConfigError` unless ``1 <= n <= 50``.
    """
    eval_env_seed(run_seed, eval_seed)  # the same checks
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= N_VARIATIONS:
        raise ConfigError(f"goals per task must be an int in [1, {N_VARIATIONS}], got {n!r}")
    goals = {}
    for task_id in task_ids:
        rng = np.random.default_rng([int(run_seed), int(eval_seed), int(task_id)])
        goals[int(task_id)] = tuple(int(i) for i in rng.choice(N_VARIATIONS, size=int(n), replace=False))
    return goals


@dataclass(frozen=True, slots=True)
class Goal:
    """The current episode's task variation: its index (None when Meta-World chose it at random),
    its goal position (``env.unwrapped._target_pos``, the state's last three numbers) and the whole
    variation vector Meta-World set (``_last_rand_vec``: object and goal positions; a few tasks,
    e.g. hammer-v3, vary only the object)."""

    task_id: int
    task: str
    variation: int | None
    position: tuple[float, ...]
    rand_vec: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "variation": self.variation,
            "goal": [round(v, 6) for v in self.position],
            "rand_vec": [round(v, 6) for v in self.rand_vec],
        }


def _task_select(env: Any) -> Any:
    """Meta-World's ``RandomTaskSelectWrapper`` inside ``env`` (the one holding ``tasks``)."""
    inner = env
    while not hasattr(inner, "toggle_sample_tasks_on_reset"):
        if not hasattr(inner, "env"):
            raise ModecError(f"{env} holds no Meta-World task-select wrapper")
        inner = inner.env
    return inner


@dataclass(frozen=True, slots=True)
class StepResult:
    """One environment step. ``next_obs`` is float32 ``(obs_dim,)`` and finite."""

    next_obs: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    success: bool


class MultiTaskEnv:
    """Several Meta-World tasks behind one env, visited round-robin, one per episode.

    ``task_names`` is the whole task set (it fixes the one-hot width ``n_tasks_total`` and the
    task ids); ``task_ids`` are the ids this env runs, in the order they are visited. The first
    :meth:`reset` starts ``task_ids[0]``, the next one ``task_ids[1]``, and so on, wrapping.
    Observations are the 39-dim Meta-World state followed by a one-hot of the task id over
    ``n_tasks_total``, float32. Each task's gymnasium env is built on its first episode (about
    0.7 s each) and seeded with :func:`task_seed` ``(seed, task_id)``: two instances with equal
    arguments give identical observations and rewards for identical actions, and each task's
    goal position varies from episode to episode. Not thread-safe (but for :meth:`build_all`'s builder).

    ``goals`` (task id -> variation indices, e.g. from :func:`sample_goals`) fixes the goals of
    those tasks instead: the task's n-th episode runs variation ``goals[task][n % len]`` (Meta-World's
    random choice is switched off for it; the variation is set with Meta-World's own
    ``set_task``, from the env's local task list). :attr:`goal` says what the current episode runs.
    ``end_on_success`` ends an episode (``terminated``) at its first successful step, for
    evaluation, where success is "at any step". ``cut_after_success`` N cuts a training episode
    (``truncated``: the value still bootstraps) N steps after its first success, so collection
    visits more goals per env step; none runs every episode to ``max_episode_steps``.
    """

    def __init__(
        self,
        task_names: Sequence[str],
        task_ids: Sequence[int],
        seed: int,
        max_episode_steps: int = META_WORLD_MAX_STEPS,
        obs: str = "state",
        image_size: int = 64,
        goals: Mapping[int, Sequence[int]] | None = None,
        end_on_success: bool = False,
        cut_after_success: int | None = None,
        aim_fingertips: bool = True,
    ) -> None:
        """Validate the settings (raising :class:`ConfigError`); builds no simulator yet.

        ``obs="pixels"`` observes the ``corner`` camera at ``image_size`` px instead of the state:
        a uint8 vector of the 3 x S x S frame (channel first, the right way up) and the task one-hot.

        ``max_episode_steps`` must be in ``[1, 500]``: Meta-World's raw env refuses to step past
        its own 500-step limit. ``seed`` must be a non-negative int. ``goals`` may name only ids of
        ``task_ids``, each with a non-empty list of indices in ``[0, 50)``.
        """
        names = tuple(task_names)
        known = _metaworld_lists()["MT50"]
        if not names:
            raise ConfigError("task_names is empty")
        for name in names:
            if name not in known:
                raise ConfigError(f"task_names: {name!r} is not a Meta-World v3 task")
        if len(set(names)) != len(names):
            raise ConfigError(f"task_names has duplicates: {names}")
        ids = tuple(int(i) for i in task_ids)
        if not ids:
            raise ConfigError("task_ids is empty; this env would have no task to run")
        if any(not 0 <= i < len(names) for i in ids) or len(set(ids)) != len(ids):
            raise ConfigError(f"task_ids must be distinct ids in [0, {len(names)}), got {ids}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ConfigError(f"seed must be a non-negative int, got {seed!r}")
        if (
            isinstance(max_episode_steps, bool)
            or not isinstance(max_episode_steps, int | np.integer)
            or not 0 < max_episode_steps <= META_WORLD_MAX_STEPS
        ):
            raise ConfigError(
                f"max_episode_steps must be an int in [1, {META_WORLD_MAX_STEPS}], got {max_episode_steps!r}"
            )
        schedule = {int(t): tuple(int(i) for i in v) for t, v in (goals or {}).items()}
        for task_id, indices in schedule.items():
            if task_id not in ids or not indices or any(not 0 <= i < N_VARIATIONS for i in indices):
                raise ConfigError(
                    f"goals: task {task_id} must be one of task_ids {ids} with variation indices in "
                    f"[0, {N_VARIATIONS}), got {indices}"
                )
        self.goals: dict[int, tuple[int, ...]] = schedule
        self._goal_resets = dict.fromkeys(schedule, 0)  # episodes started per scheduled task
        self._variation: int | None = None
        self.end_on_success = bool(end_on_success)
        if cut_after_success is not None and (isinstance(cut_after_success, bool) or cut_after_success < 0):
            raise ConfigError(f"cut_after_success must be none or an int >= 0, got {cut_after_success!r}")
        self.cut_after_success = None if cut_after_success is None else int(cut_after_success)
        self._first_success: int | None = None  # step of the running episode's first success
        self.task_names: tuple[str, ...] = names
        self.task_ids: tuple[int, ...] = ids
        self.seed = int(seed)
        self.max_episode_steps = int(max_episode_steps)
        if obs not in ("state", "pixels") or image_size < 8:
            raise ConfigError(f"obs must be state or pixels and image_size >= 8, got {obs!r}, {image_size}")
        self.pixels, self.image_size = obs == "pixels", int(image_size)
        self.n_tasks_total = len(names)
        self.obs_dim = (3 * self.image_size**2 if self.pixels else STATE_DIM) + len(names)
        self._last_state = np.zeros(STATE_DIM)
        self.action_dim = ACTION_DIM
        self._envs: dict[int, Any] = {}
        self._experts: dict[int, Any] = {}
        self._builder: threading.Thread | None = None
        self._waiting = 0  # episodes waiting for a build (the builder yields to them)
        self.aim_fingertips = aim_fingertips  # False: Meta-World's experts as they are (the hand to the goal)
        self._slot = -1  # index into task_ids of the current episode; -1 before the first reset
        self._steps = 0
        self._done = True
        self._closed = False

    @property
    def task_id(self) -> int:
        """Id (into ``task_names``) of the current episode's task; needs a prior :meth:`reset`."""
        if self._slot < 0:
            raise ModecError("MultiTaskEnv has no episode yet; call reset() first")
        return self.task_ids[self._slot]

    @property
    def task_name(self) -> str:
        """Name of the current episode's task; needs a prior :meth:`reset`."""
        return self.task_names[self.task_id]

    def build_all(self, background: bool = False) -> None:
        """Build every task's simulator now (0.7 to 3 s each: Meta-World samples a task's 50 goals
        by resetting it 50 times) instead of on its first episode.

        ``background``: on a thread of its own, in episode order, while this env is used (a
        process takes its first step after one task's build, not ten; MuJoCo releases the GIL
        while it simulates). Builds never run two at a time in the process, this env's or
        another's (Meta-World seeds NumPy's global generator while it samples goals: see
        :mod:`modec.global_rng`), so the envs are the same either way; an episode whose
        task is not built yet builds it, or waits for the thread that is building it. Pixels
        build here and now whatever ``background`` says (their GL context belongs to a thread).
        """
        if not background or self.pixels:
            for task_id in self.task_ids:
                self._env(task_id)
            return
        if self._builder is not None:
            return

        def build() -> None:
            for task_id in self.task_ids:
                while self._waiting and not self._closed:  # an episode waits for a build: it goes first
                    time.sleep(0.01)
                if self._closed:
                    return
                with global_rng.LOCK:  # one build at a time in the process
                    self._build(task_id)

        self._builder = threading.Thread(target=build, name="env-builder", daemon=True)
        self._builder.start()

    def _env(self, task_id: int) -> Any:
        env = self._envs.get(task_id)
        if env is not None:
            return env
        self._waiting += 1  # only this thread counts; build_all's thread lets it go first
        try:
            with global_rng.LOCK:  # after the build in hand, if a builder has one
                return self._build(task_id)
        finally:
            self._waiting -= 1

    def _build(self, task_id: int) -> Any:
        env = self._envs.get(task_id)
        if env is None and self._closed:
            raise ModecError("MultiTaskEnv is closed")
        if env is None:
            import gymnasium as gym
            import metaworld  # noqa: F401  (registers the Meta-World/* ids)

            name, seed = self.task_names[task_id], task_seed(self.seed, task_id)
            start = time.perf_counter()
            render: dict[str, Any] = (
                {
                    "render_mode": "rgb_array",
                    "camera_name": "corner",
                    "width": self.image_size,
                    "height": self.image_size,
                }
                if self.pixels
                else {}
            )
            env = gym.make("Meta-World/MT1", env_name=name, seed=seed, disable_env_checker=True, **render)
            if self.pixels:
                self._fast_rendering(env)
            if task_id in self.goals:
                _task_select(env).toggle_sample_tasks_on_reset(False)
            self._envs[task_id] = env
            logger.debug(
                "built %s (task id %d, seed %d) in %.2f s",
                name,
                task_id,
                seed,
                time.perf_counter() - start,
            )
        return env

    def _fast_rendering(self, env: Any) -> None:
        """STACK.md's software recipe (~100 frames/s a core): exact-size buffer, no multisampling;
        after the first frame, no shadows or reflections."""
        import mujoco

        model = env.unwrapped.model
        model.vis.global_.offwidth = model.vis.global_.offheight = self.image_size
        model.vis.quality.offsamples = 0
        env.reset()
        env.render()
        scene = env.unwrapped.mujoco_renderer._get_viewer("rgb_array").scn
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def _observe(self, state: np.ndarray) -> np.ndarray:
        if not np.isfinite(state).all():
            raise ModecError(f"{self.task_name}: simulator returned a non-finite observation")
        self._last_state = np.asarray(state, dtype=np.float64)
        if self.pixels:
            frame = self._envs[self.task_id].render()[::-1]  # MuJoCo's frames arrive upside down
            obs = np.zeros(self.obs_dim, dtype=np.uint8)
            obs[: 3 * self.image_size**2] = frame.transpose(2, 0, 1).reshape(-1)
            obs[3 * self.image_size**2 + self.task_id] = 1
            return obs
        obs = np.zeros(self.obs_dim, dtype=np.float32)
        obs[:STATE_DIM] = state
        obs[STATE_DIM + self.task_id] = 1.0
        return obs

    def reset(self) -> np.ndarray:
        """End any current episode, start one on the next task (round-robin); return its obs."""
        if self._closed:
            raise ModecError("MultiTaskEnv is closed")
        self._slot = (self._slot + 1) % len(self.task_ids)
        env = self._env(self.task_id)
        self._variation = None
        schedule = self.goals.get(self.task_id)
        if schedule is not None:
            self._variation = schedule[self._goal_resets[self.task_id] % len(schedule)]
            self._goal_resets[self.task_id] += 1
            env.unwrapped.set_task(_task_select(env).tasks[self._variation])  # local Task objects only
        state, _ = env.reset()
        self._steps = 0
        self._first_success = None
        self._done = False
        return self._observe(state)

    def rewind(self) -> None:
        """Start over as a fresh env would: the next :meth:`reset` runs ``task_ids[0]`` again, each
        task's goal schedule from its first goal. Meta-World's reset is deterministic given the
        variation (measured on every seed10 task: the same actions give the same observations, bit for
        bit), so an evaluation can rerun its goals without rebuilding the simulators."""
        self._slot = -1
        self._goal_resets = dict.fromkeys(self.goals, 0)
        self._done = True

    @property
    def goal(self) -> Goal:
        """The current episode's variation and goal position; needs a prior :meth:`reset`."""
        raw = self._envs[self.task_id].unwrapped
        return Goal(
            task_id=self.task_id,
            task=self.task_name,
            variation=self._variation,
            position=tuple(float(v) for v in np.asarray(raw._target_pos, dtype=np.float64)),
            rand_vec=tuple(float(v) for v in np.asarray(raw._last_rand_vec, dtype=np.float64)),
        )

    def step(self, action: np.ndarray) -> StepResult:
        """Apply ``action`` (shape (4,), clipped to [-1, 1]; must be finite) to the current task.

        ``truncated`` is True once the episode has ``max_episode_steps`` steps or the env says
        so; ``terminated`` is Meta-World's (always False: it never ends on success), or, with
        ``end_on_success``, True at the first successful step. After either is True the next call
        must be :meth:`reset`, or :class:`ModecError` is raised.
        """
        if self._done:
            raise ModecError("no running episode: call reset() first (or after it ended)")
        act = np.asarray(action, dtype=np.float32)
        if act.shape != (ACTION_DIM,) or not np.isfinite(act).all():
            raise ModecError(f"action must be finite with shape ({ACTION_DIM},), got {action!r}")
        state, reward, terminated, truncated, info = self._envs[self.task_id].step(np.clip(act, -1.0, 1.0))
        self._steps += 1
        success = float(info.get("success", 0.0)) == 1.0
        if success and self._first_success is None:
            self._first_success = self._steps
        truncated = bool(truncated) or self._steps >= self.max_episode_steps
        if self.cut_after_success is not None and self._first_success is not None:
            truncated = truncated or self._steps >= self._first_success + self.cut_after_success
        terminated = bool(terminated) or (self.end_on_success and success)
        self._done = terminated or truncated
        reward = float(reward)
        if not math.isfinite(reward):
            raise ModecError(f"{self.task_name}: simulator returned reward {reward}")
        return StepResult(
            next_obs=self._observe(state),
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            success=success,
        )

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World's scripted expert for the current task, given one of our observations.

        The one-hot is stripped and the 39-dim state handed to ``metaworld.policies`` (for
        :data:`TCP_AIMED_TASKS` with the goal raised so that the fingertips reach it); the result
        is float32 ``(4,)`` clipped to [-1, 1].
        """
        obs = np.asarray(obs)
        if obs.shape != (self.obs_dim,):
            raise ModecError(f"obs must have shape ({self.obs_dim},), got {obs.shape}")
        task_id = self.task_id
        expert = self._experts.get(task_id)
        if expert is None:
            from metaworld.policies import ENV_POLICY_MAP

            # every value is a concrete Policy subclass; mypy infers the dict(...) as dict[str, type[Policy]]
            expert = self._experts[task_id] = ENV_POLICY_MAP[self.task_names[task_id]]()  # type: ignore[abstract]
        state = self._last_state if self.pixels else obs[:STATE_DIM].astype(np.float64)
        if self.aim_fingertips and self.task_names[task_id] in TCP_AIMED_TASKS:  # see TCP_AIMED_TASKS
            state = state.copy()
            state[-1] += TCP_BELOW_HAND
        with warnings.catch_warnings():
            # the experts warn whenever their gain saturates; harmless, the action is clipped
            warnings.simplefilter("ignore", UserWarning)
            action = expert.get_action(state)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)

    def close(self) -> None:
        """Close every env built so far; idempotent. The instance cannot be reset afterwards."""
        self._closed = True
        self._done = True
        if self._builder is not None:
            self._builder.join()  # it stops after the build in hand
        for env in self._envs.values():
            env.close()
        self._envs.clear()

    def __enter__(self) -> MultiTaskEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
