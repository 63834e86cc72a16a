"""Hashes that tell whether a change kept behaviour: for restructurings that must not change what runs.

``run DIR``: per actor, sha256 of the obs, action, constraint and miss columns of a run's replay log,
rows ordered by env step. With ``modec up --steps 1500 --sac.learning-starts 5000`` no update
happens, so only version-0 weights act and the hashes are the same on every run of the same code
(for ``--policy modec`` add ``--modec.adapter-samples 5000``: a fitted adapter is published at a
moment that depends on timing, so the rows after it are not reproducible).

``learners [POLICY ...]``: every policy's learner driven in one process on real rollouts (two
devices, two tasks, a fixed sequence of replay adds, ``maintain`` calls and due updates), then the
acting network's parameters hashed: the same code gives the same hash, run after run.

    python tools/behaviour_hashes.py run runs/<id>
    python tools/behaviour_hashes.py learners
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modec.acting.batching import TransitionBatcher
from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.envs import MultiTaskEnv, resolve_tasks
from modec.learning.flow_control import TrainingPlan
from modec.learning.ingest import replay_rows
from modec.learning.replay import ReplayBuffer
from modec.learning.replay_log import ReplayLog
from modec.policies import EnvSpec, available, get_builder
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.wire.codec import decode
from modec.wire.models import TransitionBatch

RUN_COLUMNS = ("obs", "action", "constraint_ms", "deadline_miss")


def run_hashes(folder: Path) -> dict[str, tuple[int, str]]:
    """Actor id -> (rows, first 16 hex of the sha256 of its RUN_COLUMNS ordered by env step)."""
    replay_log = ReplayLog(folder / "learner" / "replay-log")
    rows: dict[str, list[dict[str, np.ndarray]]] = {}
    for _index, payload in replay_log.read(replay_log.first_record):
        batch = decode(payload, TransitionBatch)
        rows.setdefault(batch.actor_id, []).append({k: batch[k] for k in ("env_step", *RUN_COLUMNS)})
    replay_log.close()
    out = {}
    for actor, batches in sorted(rows.items()):
        columns = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]}
        order = np.argsort(columns["env_step"], kind="stable")
        digest = hashlib.sha256()
        for name in RUN_COLUMNS:
            digest.update(np.ascontiguousarray(columns[name][order]).tobytes())
        out[actor] = (len(order), digest.hexdigest()[:16])
    return out


def _tensor_hash(state: dict[str, Any]) -> str:
    digest = hashlib.sha256()
    for name in sorted(state):
        digest.update(name.encode())
        digest.update(state[name].detach().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def learner_hash(name: str, steps: int = 800, chunk: int = 50) -> tuple[dict[str, int], str]:
    """Updates per schedule and the acting network's hash after a fixed, in-process training sequence."""
    torch.manual_seed(0)
    tasks = "reach-v3,button-press-v3"
    env_spec, net = EnvSpec.of_tasks(tasks), ModularNetConfig()
    sac = SACConfig.preset("tiny").replace(learning_starts=200, replay_ratio=0.25, batch_size=32)
    builder = get_builder(name)
    if builder.config is not None:  # latency tables and adapters fitted within the sequence
        field = "adapter_samples" if name == "modec" else "latency_samples"
        changes: dict[str, Any] = {field: 300}
        if name == "modec":
            changes.update(selector_batch=32, distill_batch=32, distill_start=400, adapter_epochs=5)
        builder = type(builder)(type(builder.config)(**{**builder.config.model_dump(), **changes}))
    spec = builder.spec(env_spec, net)
    learner = builder.make_learner(env_spec, net, sac, 0)
    replay = ReplayBuffer(spec, sac.buffer_size, seed=0)
    plan = TrainingPlan(learner.schedules)
    actors = []
    for i, device in enumerate(("orin", "xavier")):
        env = MultiTaskEnv(resolve_tasks(tasks), [i % 2, (i + 1) % 2], seed=i, max_episode_steps=100)
        policy = builder.make_policy(env_spec, net, device, seed=i)
        rollout = Rollout(env, policy, get_profile(device), seed=i)
        actors.append((device, rollout, TransitionBatcher(spec, f"{device}-0", device, name, chunk, 1e9)))
    constraint = {"orin": 10.0, "xavier": 16.0}
    received, by_device = 0, dict.fromkeys(constraint, 0)
    for _ in range(steps // chunk):
        for device, rollout, batcher in actors:
            for _ in range(chunk):
                batcher.add(rollout.step(constraint[device], 0))
            batch = batcher.take()
            assert batch is not None
            replay.add(replay_rows(batch))
            received += chunk
            by_device[device] += chunk
            learner.maintain(replay, dict(by_device))
            due = plan.due(received, len(replay))
            for schedule in plan.schedules:
                for _ in range(due[schedule.name] - learner.done(schedule.name)):
                    learner.update(schedule, replay.sample(schedule.batch_size, schedule.columns))
    return {s.name: learner.done(s.name) for s in plan.schedules}, _tensor_hash(learner.network.state_dict())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    sub.add_parser("run", help="hash a run folder's replay log per actor").add_argument("folder", type=Path)
    sub.add_parser("learners", help="hash every learner after a fixed training sequence").add_argument(
        "policies", nargs="*", default=list(available())
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.what == "run":
        for actor, (n, digest) in run_hashes(args.folder).items():
            print(f"{actor}\t{n}\t{digest}")
    else:
        for name in args.policies:
            done, digest = learner_hash(name)
            print(f"{name}\t{done}\t{digest}", flush=True)


if __name__ == "__main__":
    main()
