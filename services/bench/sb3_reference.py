"""Stable-Baselines3's SAC update rate, timed the way ``services.bench.sac`` times ours.

Run by file path with an interpreter that has stable-baselines3 (it is not a dependency of
modec, and this file imports nothing of modec)::

    python3 -m venv /tmp/sb3-venv && /tmp/sb3-venv/bin/pip install torch==2.13.0 stable-baselines3==2.9.2
    /tmp/sb3-venv/bin/python services/bench/sb3_reference.py --threads 1 --batch 60 128 256

``python -m services.bench.sac --sb3-python /tmp/sb3-venv/bin/python`` runs it beside ours, both
sides alternating in one run. What is timed: ``SAC.train(gradient_steps=K)``, which samples a
minibatch from a filled replay buffer and does one full update (critic, actor, temperature,
Polyak target) per gradient step: the same work as ours, sampling included. Its per-call logging
is amortised over K = ``--gradient-steps`` updates (64: SB3 at its cheapest). Network: SB3's
``MlpPolicy`` with ``net_arch=[256, 256]`` for the actor and each of the two critics, ReLU,
learned temperature, target update every step; the replay holds 100,000 random transitions of a
49-dim state and a 4-dim action (modec's seed10 shape). One JSON line per batch size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure


class ShapeOnly(gym.Env):
    """An environment that only declares the spaces SB3 builds its networks from (never stepped)."""

    def __init__(self, obs_dim: int, action_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # pragma: no cover - unused
        return np.zeros(self.observation_space.shape, np.float32), {}

    def step(self, action):  # pragma: no cover - unused
        return np.zeros(self.observation_space.shape, np.float32), 0.0, False, False, {}


def filled_model(batch_size: int, obs_dim: int, action_dim: int, buffer_size: int, seed: int) -> SAC:
    model = SAC(
        "MlpPolicy",
        ShapeOnly(obs_dim, action_dim),
        buffer_size=buffer_size,
        batch_size=batch_size,
        learning_starts=0,
        policy_kwargs={"net_arch": [256, 256]},
        device="cpu",
        seed=seed,
    )
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(seed)
    rb = model.replay_buffer
    rb.observations[:] = rng.standard_normal(rb.observations.shape, dtype=np.float32)
    rb.next_observations[:] = rng.standard_normal(rb.next_observations.shape, dtype=np.float32)
    rb.actions[:] = rng.uniform(-1, 1, rb.actions.shape).astype(np.float32)
    rb.rewards[:] = rng.standard_normal(rb.rewards.shape, dtype=np.float32)
    rb.dones[:] = rng.random(rb.dones.shape) < 0.01
    rb.pos, rb.full = 0, True
    return model


def measure(model: SAC, batch_size: int, seconds: float, gradient_steps: int, warmup: int) -> dict[str, float]:
    model.train(gradient_steps=warmup, batch_size=batch_size)
    updates = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        model.train(gradient_steps=gradient_steps, batch_size=batch_size)
        updates += gradient_steps
    return {"updates_per_s": updates / elapsed, "ms_per_update": 1000.0 * elapsed / updates}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, nargs="+", default=[60, 128, 256])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--gradient-steps", type=int, default=64)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--obs-dim", type=int, default=49)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    import stable_baselines3

    for batch_size in args.batch:
        model = filled_model(batch_size, args.obs_dim, args.action_dim, args.buffer_size, args.seed)
        result = measure(model, batch_size, args.seconds, args.gradient_steps, args.warmup)
        line = {"side": "sb3", "version": stable_baselines3.__version__, "threads": args.threads}
        sys.stdout.write(json.dumps({**line, "batch_size": batch_size, **result}) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    main()
