"""Median time of one update of each schedule of a policy's learner, on real rollouts.

The policy acts on the seed's ten tasks (Orin, a 12 ms constraint, the experts' labels on every
step) for ``--steps`` env steps into a replay buffer; then every schedule of its learner runs
``--updates`` updates (a tenth of them for the rare schedules, ratio under 0.1) and the median
time of one is printed. One torch thread, as the learner service runs.

    python tools/learner_update_times.py modec --learning dagger
    python tools/learner_update_times.py static dsnet --learning sac
"""

from __future__ import annotations

import argparse
import time
from typing import cast

import numpy as np
import torch

from modec.acting.batching import TransitionBatcher
from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.envs import MultiTaskEnv, resolve_tasks
from modec.imitation.config import LEARNING_MODES, Learning, LearningPlan
from modec.learning.ingest import replay_rows
from modec.learning.replay import ReplayBuffer
from modec.policies import EnvSpec, available, get_builder
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig

TASKS = "seed10"
SAMPLING_STEPS = 500  # each policy's device-sampling phase, shortened so that the rollouts reach its fitted choices


def update_times(name: str, learning: str, steps: int, updates: int) -> dict[str, float]:
    """Schedule -> median ms of one update of ``name``'s learner."""
    torch.manual_seed(0)
    env_spec, net = EnvSpec.of_tasks(TASKS), ModularNetConfig()
    plan = LearningPlan(cast(Learning, learning))
    builder = get_builder(name)
    config = builder.config
    if config is not None:
        fields = type(config).model_fields
        field = "adapter_samples" if "adapter_samples" in fields else "latency_samples"
        if field in fields:
            config = type(config)(**{**config.model_dump(), field: SAMPLING_STEPS})
    builder = type(builder)(config, plan)
    spec = builder.spec(env_spec, net)
    learner = builder.make_learner(env_spec, net, SACConfig.preset("small"), 0)
    replay = ReplayBuffer(spec, max(steps, 1000), seed=0)
    env = MultiTaskEnv(resolve_tasks(TASKS), list(range(10)), seed=0, max_episode_steps=200)
    policy = builder.make_policy(env_spec, net, "orin", seed=0)
    rollout = Rollout(env, policy, get_profile("orin"), seed=0, experts=True)
    batcher = TransitionBatcher(spec, "orin-0", "orin", name, 50, 1e9)
    received = 0
    for _ in range(steps // 50):
        for _ in range(50):
            batcher.add(rollout.step(12.0, 0))
        batch = batcher.take()
        assert batch is not None
        replay.add(replay_rows(batch))
        received += 50
        learner.maintain(replay, {"orin": received})
    env.close()
    medians = {}
    for schedule in learner.schedules:
        n = updates if schedule.ratio >= 0.1 else max(3, updates // 10)
        for _ in range(3):  # warm-up
            learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
        times = []
        for _ in range(n):
            minibatch = replay.sample(schedule.batch_size, schedule.columns)
            start = time.perf_counter()
            learner.update(schedule, minibatch)
            times.append(time.perf_counter() - start)
        medians[schedule.name] = float(np.median(times)) * 1e3
    return medians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policies", nargs="*", help=f"policies to time, of {', '.join(available())} (default: all)")
    parser.add_argument("--learning", choices=LEARNING_MODES, default="dagger")
    parser.add_argument("--steps", type=int, default=2500, help="env steps collected first")
    parser.add_argument("--updates", type=int, default=30, help="timed updates per schedule")
    args = parser.parse_args()
    unknown = [name for name in args.policies if name not in available()]
    if unknown:
        parser.error(f"unknown policies {unknown}: choose from {', '.join(available())}")
    torch.set_num_threads(1)
    for name in args.policies or sorted(available()):
        for schedule, ms in update_times(name, args.learning, args.steps, args.updates).items():
            print(f"{name}\t{schedule}\t{ms:.1f} ms", flush=True)


if __name__ == "__main__":
    main()
