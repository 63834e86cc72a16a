"""How many SAC updates a second this machine does, on random data (sizes the presets' ratios).

    python -m modec.sac.bench --threads 1 --batch 60 128 256 --seconds 5

Measured on the 2-core CPU: with 2 torch threads, any other busy process (an actor) makes OpenMP's
spin-waiting collapse the update rate (4 updates/s instead of 90 at batch 256); beside actors use
1 thread, or set OMP_WAIT_POLICY=PASSIVE before torch starts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from modec.sac.config import SACConfig
from modec.sac.learning import SAC

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL's range


class MLPActor(nn.Module):
    """A plain Gaussian actor (CleanRL's), for benchmarks: MLP trunk, mean and log-std heads."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for fan_in, fan_out in zip([obs_dim, *hidden[:-1]], hidden, strict=True):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(hidden[-1], action_dim)
        self.log_std = nn.Linear(hidden[-1], action_dim)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        features = self.trunk(obs)
        log_std = torch.tanh(self.log_std(features))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return self.mean(features), log_std


def random_minibatch(batch_size: int, obs_dim: int, action_dim: int, generator: torch.Generator) -> dict[str, Tensor]:
    """A minibatch shaped like ``ReplayBuffer.sample``'s, filled with noise."""
    return {
        "obs": torch.randn(batch_size, obs_dim, generator=generator),
        "action": torch.rand(batch_size, action_dim, generator=generator) * 2 - 1,
        "reward": torch.randn(batch_size, generator=generator),
        "next_obs": torch.randn(batch_size, obs_dim, generator=generator),
        "terminated": torch.rand(batch_size, generator=generator) < 0.01,
    }


def measure_updates_per_s(
    *,
    config: SACConfig,
    actor_factory: Callable[[int, int], nn.Module] = MLPActor,
    obs_dim: int = 49,
    action_dim: int = 4,
    seconds: float = 3.0,
    warmup_updates: int = 50,
    seed: int = 0,
) -> dict[str, float]:
    """Time real ``SAC.update`` calls for ``seconds`` after ``warmup_updates`` untimed ones.

    ``actor_factory(obs_dim, action_dim)`` builds the actor. Uses the current torch thread count.
    """
    sac = SAC(actor_factory(obs_dim, action_dim), obs_dim, action_dim, config, seed)
    generator = torch.Generator().manual_seed(seed)
    minibatches = [random_minibatch(config.batch_size, obs_dim, action_dim, generator) for _ in range(16)]
    for i in range(warmup_updates):
        sac.update(minibatches[i % len(minibatches)])
    updates = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        sac.update(minibatches[updates % len(minibatches)])
        updates += 1
    return {
        "updates_per_s": updates / elapsed,
        "ms_per_update": 1000.0 * elapsed / updates,
        "batch_size": config.batch_size,
    }


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help="SAC preset to start from")
    parser.add_argument("--batch", type=int, nargs="+", default=[60, 128, 256])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one per process)")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--obs-dim", type=int, default=49)
    parser.add_argument("--action-dim", type=int, default=4)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    for batch_size in args.batch:
        config = SACConfig.preset(args.preset).replace(batch_size=batch_size)
        result = measure_updates_per_s(
            config=config, obs_dim=args.obs_dim, action_dim=args.action_dim, seconds=args.seconds
        )
        sys.stdout.write(json.dumps({"threads": args.threads, **result}) + "\n")


if __name__ == "__main__":
    main()
