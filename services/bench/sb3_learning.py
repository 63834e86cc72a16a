"""Stable-Baselines3's SAC trained and evaluated on modec's tasks and goals (the reference side of
``python -m services.bench.learning``).

Run by file path with an interpreter that has stable-baselines3 and Meta-World (not dependencies
of modec); only :mod:`modec.envs` is imported from modec (``PYTHONPATH=<checkout>/shared``),
so both sides step the same environments and are evaluated on the same goals::

    PYTHONPATH=shared /tmp/sb3-venv/bin/python services/bench/sb3_learning.py --tasks seed10 --steps 60000 \\
        --seed 0 --out /tmp/sb3-0

Training: one ``MultiTaskEnv`` visiting the tasks round-robin, one episode each (Meta-World's 500
steps), the task one-hot after the 39-d state; SB3's ``MlpPolicy`` with ``net_arch=[256, 256]``
for the actor and each critic, learned temperature, ``train_freq`` env steps per gradient step
(4: replay ratio 0.25), ``batch_size`` 128, 1,000 steps of random actions first (SB3's
``learning_starts``). Evaluation: the mean action on ``--goals`` goals per task, the goals
:func:`modec.envs.sample_goals` draws for (``--seed``, evaluation seed 0) in the env
:func:`modec.envs.eval_env_seed` seeds, each episode ending at its first success: exactly what
``modec eval RUN --goals N --seeds 1`` runs for a run of that seed. Writes ``result.json``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC

from modec.envs import MultiTaskEnv, eval_env_seed, resolve_tasks, sample_goals


class TaskEnv(gym.Env):
    """A :class:`MultiTaskEnv` as a gymnasium env (obs: state + one-hot, float32)."""

    def __init__(self, env: MultiTaskEnv) -> None:
        self.env = env
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (env.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (env.action_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        return self.env.reset(), {}

    def step(self, action):
        r = self.env.step(np.asarray(action, dtype=np.float32))
        return r.next_obs, r.reward, r.terminated, r.truncated, {"success": r.success}


def evaluate(model: SAC, tasks: tuple[str, ...], seed: int, goals: int, max_steps: int) -> dict[str, list[bool]]:
    task_ids = list(range(len(tasks)))
    chosen = sample_goals(seed, 0, task_ids, goals)
    env = MultiTaskEnv(
        tasks, task_ids, seed=eval_env_seed(seed, 0), max_episode_steps=max_steps, goals=chosen, end_on_success=True
    )
    successes: dict[str, list[bool]] = {t: [] for t in tasks}
    for _ in range(goals * len(tasks)):
        obs, done, success = env.reset(), False, False
        task = tasks[env.task_id]
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            r = env.step(np.asarray(action, dtype=np.float32))
            success |= r.success
            done, obs = r.terminated or r.truncated, r.next_obs
        successes[task].append(bool(success))
    env.close()
    return successes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="seed10")
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--goals", type=int, default=10)
    parser.add_argument("--train-freq", type=int, default=4)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--max-episode-steps", type=int, default=500)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tasks = resolve_tasks(args.tasks)
    env = TaskEnv(
        MultiTaskEnv(tasks, list(range(len(tasks))), seed=args.seed, max_episode_steps=args.max_episode_steps)
    )
    model = SAC(
        "MlpPolicy",
        env,
        policy_kwargs={"net_arch": [256, 256]},
        batch_size=args.batch,
        train_freq=args.train_freq,
        gradient_steps=1,
        learning_starts=1_000,
        buffer_size=100_000,
        seed=args.seed,
        verbose=0,
        device="cpu",
    )
    started = time.monotonic()
    model.learn(total_timesteps=args.steps)
    train_s = time.monotonic() - started
    successes = evaluate(model, tasks, args.seed, args.goals, args.max_episode_steps)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {
        "system": "sb3",
        "seed": args.seed,
        "tasks": list(tasks),
        "steps": args.steps,
        "replay_ratio": 1 / args.train_freq,
        "batch_size": args.batch,
        "train_s": round(train_s, 1),
        "successes": successes,
    }
    (args.out / "result.json").write_text(json.dumps(result, indent=1))
    print(json.dumps({k: v for k, v in result.items() if k != "successes"}))


if __name__ == "__main__":
    main()
