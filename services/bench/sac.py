"""How many SAC updates a second this machine does: sampling from a filled replay plus one full
update (critic, actor, temperature, target), on random data. Sizes the presets' ratios and
compares the update with Stable-Baselines3's side by side::

    python -m services.bench.sac --threads 1 2 --batch 60 128 256 --seconds 3
    python -m services.bench.sac --sb3-python /tmp/sb3-venv/bin/python     # SB3 beside ours

With ``--sb3-python`` the two sides alternate in one run (ours in this process, SB3 in a child
process running ``modec/sac/sb3_reference.py``), round after round, and the fastest round of each
side is compared. Both use the same network: a Gaussian MLP actor and two Q-MLPs, [256, 256],
ReLU, on a 49-dim state and a 4-dim action, with a replay of 100,000 random transitions.

Measured on the 2-core CPU: with 2 torch threads, any other busy process (an actor) makes OpenMP's
spin-waiting collapse the update rate (4 updates/s instead of 90 at batch 256; 24 instead of 49
inside the fleet even with OMP_WAIT_POLICY=PASSIVE); beside actors use 1 thread.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from modec.learning.replay import ReplayBuffer
from modec.sac.config import SACConfig
from modec.sac.learning import SAC, SAC_COLUMNS
from modec.transitions import TransitionSpec

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL's range
SB3_REFERENCE = Path(__file__).with_name("sb3_reference.py")
REPLAY_ROWS = 100_000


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


def filled_replay(obs_dim: int, action_dim: int, rows: int = REPLAY_ROWS, seed: int = 0) -> ReplayBuffer:
    """A replay of the core SAC columns holding ``rows`` random transitions."""
    spec = TransitionSpec.of(obs_dim, action_dim)
    replay = ReplayBuffer(spec, rows, seed=seed)
    rng = np.random.default_rng(seed)
    columns = spec.allocate(rows, spec.replay)
    for array in columns.values():
        if array.dtype.kind == "f":
            array[...] = rng.standard_normal(array.shape)
    columns["action"][...] = rng.uniform(-1, 1, columns["action"].shape)
    columns["terminated"][...] = rng.random(rows) < 0.01
    replay.add(columns)
    return replay


def measure_updates_per_s(
    *,
    config: SACConfig,
    actor_factory: Callable[[int, int], nn.Module] = MLPActor,
    obs_dim: int = 49,
    action_dim: int = 4,
    seconds: float = 3.0,
    warmup_updates: int = 50,
    seed: int = 0,
    replay: ReplayBuffer | None = None,
) -> dict[str, float]:
    """Time ``replay.sample`` plus a real ``SAC.update`` for ``seconds`` after ``warmup_updates``.

    ``actor_factory(obs_dim, action_dim)`` builds the actor; ``replay`` defaults to a filled one
    of :data:`REPLAY_ROWS` random rows. Uses the current torch thread count.
    """
    sac = SAC(actor_factory(obs_dim, action_dim), obs_dim, action_dim, config, seed)
    replay = replay if replay is not None else filled_replay(obs_dim, action_dim, seed=seed)
    batch = config.batch_size
    for _ in range(warmup_updates):
        sac.update(replay.sample(batch, SAC_COLUMNS))
    updates = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        sac.update(replay.sample(batch, SAC_COLUMNS))
        updates += 1
    return {
        "updates_per_s": updates / elapsed,
        "ms_per_update": 1000.0 * elapsed / updates,
        "batch_size": batch,
    }


def sb3_updates_per_s(python: str, threads: int, batches: Sequence[int], seconds: float) -> dict[int, float]:
    """Stable-Baselines3's figures from ``sb3_reference.py`` run by ``python``: batch -> updates/s."""
    command = [python, str(SB3_REFERENCE), "--threads", str(threads), "--seconds", str(seconds), "--batch"]
    done = subprocess.run([*command, *map(str, batches)], capture_output=True, text=True, timeout=600)
    if done.returncode != 0:
        raise RuntimeError(f"{python} {SB3_REFERENCE.name} failed ({done.returncode}): {done.stderr[-2000:]}")
    lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return {int(line["batch_size"]): float(line["updates_per_s"]) for line in lines}


def side_by_side(
    sb3_python: str | None,
    batches: Sequence[int] = (60, 128, 256),
    threads: Sequence[int] = (1, 2),
    seconds: float = 3.0,
    rounds: int = 2,
    preset: str = "small",
) -> dict:
    """Ours (and SB3's, given its interpreter) on the same MLP network, alternating, ``rounds``
    times; each figure is its side's fastest round. Keys: ``batch_B`` then ``threads_T``."""
    replay = filled_replay(49, 4)
    ours: dict[str, dict[str, list[float]]] = {}
    theirs: dict[str, dict[str, list[float]]] = {}
    previous = torch.get_num_threads()
    try:
        for _ in range(rounds):
            for t in threads:
                torch.set_num_threads(t)
                for b in batches:
                    config = SACConfig.preset(preset).replace(batch_size=b)
                    rate = measure_updates_per_s(config=config, seconds=seconds, replay=replay)["updates_per_s"]
                    ours.setdefault(f"batch_{b}", {}).setdefault(f"threads_{t}", []).append(rate)
                if sb3_python:
                    for b, rate in sb3_updates_per_s(sb3_python, t, batches, seconds).items():
                        theirs.setdefault(f"batch_{b}", {}).setdefault(f"threads_{t}", []).append(rate)
    finally:
        torch.set_num_threads(previous)
    best = lambda runs: {b: {t: round(max(r), 1) for t, r in ts.items()} for b, ts in runs.items()}  # noqa: E731
    result: dict = {"network": "MLP actor and twin Q [256, 256], obs 49, action 4", "ours": best(ours)}
    result["ours_rounds"] = ours
    if sb3_python:
        result["sb3"] = best(theirs)
        result["sb3_rounds"] = theirs
        result["ratio"] = {
            b: {t: round(result["ours"][b][t] / result["sb3"][b][t], 3) for t in ts} for b, ts in result["sb3"].items()
        }
    return result


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", help="SAC preset to start from")
    parser.add_argument("--batch", type=int, nargs="+", default=[60, 128, 256])
    parser.add_argument("--threads", type=int, nargs="+", default=[1], help="torch thread counts to time")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--obs-dim", type=int, default=49)
    parser.add_argument("--action-dim", type=int, default=4)
    parser.add_argument("--sb3-python", default=None, help="interpreter with stable-baselines3: time it beside ours")
    parser.add_argument("--rounds", type=int, default=2, help="--sb3-python: rounds of both sides")
    args = parser.parse_args(argv)
    if args.sb3_python:
        result = side_by_side(args.sb3_python, args.batch, args.threads, args.seconds, args.rounds, args.preset)
        sys.stdout.write(json.dumps(result) + "\n")
        return
    for threads in args.threads:
        torch.set_num_threads(threads)
        for batch_size in args.batch:
            config = SACConfig.preset(args.preset).replace(batch_size=batch_size)
            result = measure_updates_per_s(
                config=config, obs_dim=args.obs_dim, action_dim=args.action_dim, seconds=args.seconds
            )
            sys.stdout.write(json.dumps({"threads": threads, **result}) + "\n")


if __name__ == "__main__":
    main()
