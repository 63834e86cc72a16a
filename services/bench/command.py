"""``modec bench``: the system's speed figures, each against its goal (issue 9), printed as a
table and written to bench.json under stable keys.

* ``raw``: env steps/s of one process (env + policy forward + latency charge, no transport)
  against the bare Meta-World step (``gym.make("Meta-World/MT1")``, random actions) on the same
  tasks, alternated for ``--rounds`` rounds before the fleet and one after, the fastest round of
  each: ``raw.to_metaworld`` (the policy network's update is timed the same way, for the bound);
* ``sac``: our update (replay sampling included) on the MLP [256, 256] network at batch 60, 128
  and 256 with 1 and 2 threads (``sac.updates_per_s.batch_B.threads_T``), beside
  Stable-Baselines3's when ``--sb3-python`` names an interpreter that has it (``sac.to_sb3``);
  and the update of the policy's own network at the preset's batch (``sac.policy``);
* ``fleet``: ``modec up``'s default shape (one actor per ``--devices`` entry, the evaluator,
  flow control, Rerun files) for ``--fleet-steps`` steps per actor: env steps/s against the bound
  the isolated costs give, ``cores / (raw step + replay_ratio x 1-thread update)``
  (``fleet.to_bound``); transition publish-to-receive and collect-to-replay latency; the time
  for a weight version to reach every actor;
* ``transport``: two bare processes, flat out (messages/s) and paced (latency).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.envs import STATE_DIM, MultiTaskEnv, resolve_tasks, task_seed
from modec.errors import ModecError
from modec.files import write_json_atomic
from modec.policies import EnvSpec, get_builder
from modec.sac.config import SACConfig
from modec.settings import CommandSettings, DeviceName, PolicyName, SacPreset, TaskSet
from modec.topology import ModularNetConfig
from services.bench.sac import filled_replay, measure_updates_per_s, side_by_side

GOALS = {
    # key in bench.json -> (comparison, goal): issue 9
    "fleet.to_bound": (">=", 0.8),
    "sac.to_sb3.min": (">=", 2.0),
    "raw.to_metaworld": (">=", 0.5),
    "fleet.transport_latency_ms.p99": ("<=", 5.0),
    "fleet.weight_reach_all_ms.p99": ("<=", 50.0),
}
MIN_WEIGHT_VERSIONS = 50  # the weights goal counts only over at least this many versions


class BenchSettings(CommandSettings):
    """What to measure and for how long."""

    model_config = SettingsConfigDict(env_prefix="MODEC_BENCH_")

    out: Path = Field(default=Path("runs/bench"), description="folder for bench.json and the fleet run")
    tasks: TaskSet = Field(default="seed10", description="task set")
    policy: PolicyName = Field(default="static", description="policy to run")
    raw_steps: int = Field(default=3000, ge=100, description="steps of each single-process measurement")
    rounds: int = Field(default=2, ge=1, description="rounds of the raw and SAC measurements (fastest kept)")
    devices: list[DeviceName] = Field(
        default=["nano", "xavier", "orin"],
        min_length=1,
        description="the fleet's actors, one per entry (modec up's default)",
    )
    fleet_steps: int = Field(default=6000, ge=100, description="env steps per actor in the fleet measurement")
    sac_preset: SacPreset = Field(default="small", description="SAC preset (batch size, replay ratio) of the fleet")
    sac_seconds: float = Field(default=3.0, gt=0, description="how long to time each SAC configuration")
    sac_batches: list[Annotated[int, Field(ge=1)]] = Field(
        default=[60, 128, 256], min_length=1, description="batch sizes of the SAC comparison"
    )
    sb3_python: str | None = Field(
        default=None, description="a Python with stable-baselines3 (a scratch venv): time its update beside ours"
    )
    seed: int = Field(default=0, ge=0, description="seed")

    @field_validator("sb3_python")
    @classmethod
    def _runnable(cls, value: str | None) -> str | None:
        if value is not None and not (shutil.which(value) or os.access(value, os.X_OK)):
            raise ValueError(
                f"{value!r} is not a Python this machine can run; make a scratch venv with "
                "'python3 -m venv /tmp/sb3-venv && /tmp/sb3-venv/bin/pip install torch==2.13.0 stable-baselines3' "
                "and give --sb3-python /tmp/sb3-venv/bin/python"
            )
        return value

    transition_batch: int = Field(default=64, ge=1, description="transitions per message in the transport benchmark")
    transport_messages: int = Field(default=5000, ge=100, description="messages in the flat-out transport run")
    transport_rate_hz: float = Field(default=500.0, gt=0, description="message rate of the paced transport run")
    load: bool = Field(
        default=False, description="instead: a live learner under --load-factor x the default modec up's rate"
    )
    nominal_s: float = Field(default=60.0, ge=10, description="--load: how long the default modec up runs to measure")
    load_s: float = Field(default=60.0, gt=0, description="--load: how long the load lasts")
    load_factor: float = Field(default=10.0, gt=0, description="--load: offered rate as a multiple of the nominal")
    load_streams: int = Field(default=30, ge=1, description="--load: synthetic actor streams sharing the load")
    load_flow_control: bool = Field(
        default=True, description="--load: the streams keep to the learner's credits, as actors do by default"
    )


def metaworld_steps_per_s(tasks: tuple[str, ...], steps: int, seed: int) -> float:
    """Meta-World's own step: its gymnasium envs for ``tasks`` (built first), uniformly random
    actions, one task per episode in turn (as MultiTaskEnv visits them), reset at truncation."""
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/*)

    envs = [
        gym.make("Meta-World/MT1", env_name=name, seed=task_seed(seed, i), disable_env_checker=True)
        for i, name in enumerate(tasks)
    ]
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 4)).astype(np.float32)
    try:
        current = 0
        envs[current].reset()
        start = time.perf_counter()
        for action in actions:
            *_, terminated, truncated, _info = envs[current].step(action)
            if terminated or truncated:
                current = (current + 1) % len(envs)
                envs[current].reset()
        return steps / (time.perf_counter() - start)
    finally:
        for env in envs:
            env.close()


def raw_steps_per_s(s: BenchSettings) -> float:
    """One actor's step without transport: decide, charge (Orin), apply the deadline, step the env."""
    names = resolve_tasks(s.tasks)
    env = MultiTaskEnv(names, range(len(names)), seed=s.seed)
    policy = get_builder(s.policy).make_policy(EnvSpec(env.obs_dim, env.action_dim), ModularNetConfig())
    rollout = Rollout(env, policy, get_profile("orin"), seed=s.seed)
    env.build_all()  # build every task's simulator before timing
    try:
        for _ in range(200):
            rollout.step(12.0, 0)
        start = time.perf_counter()
        for _ in range(s.raw_steps):
            rollout.step(12.0, 0)
        return s.raw_steps / (time.perf_counter() - start)
    finally:
        env.close()


def raw_rounds(s: BenchSettings, rounds: int, into: dict[str, list[float]]) -> None:
    """``rounds`` alternations of the bare Meta-World step and the raw actor step, appended."""
    torch.set_num_threads(1)
    for _ in range(rounds):
        into.setdefault("metaworld_steps_per_s", []).append(
            metaworld_steps_per_s(resolve_tasks(s.tasks), s.raw_steps, s.seed)
        )
        into.setdefault("steps_per_s", []).append(raw_steps_per_s(s))


def raw_figures(s: BenchSettings, runs: dict[str, list[float]]) -> dict:
    """The fastest round of each side, and their ratio."""
    best_raw, best_bare = max(runs["steps_per_s"]), max(runs["metaworld_steps_per_s"])
    return {
        "steps_per_s": round(best_raw, 1),
        "ms_per_step": round(1e3 / best_raw, 4),
        "metaworld_steps_per_s": round(best_bare, 1),
        "metaworld_ms_per_step": round(1e3 / best_bare, 4),
        "to_metaworld": round(best_raw / best_bare, 3),
        "rounds": {name: [round(r, 1) for r in values] for name, values in runs.items()},
        "steps": s.raw_steps,
        "policy": s.policy,
    }


def policy_update_rounds(s: BenchSettings, rounds: int, into: dict[str, list[float]]) -> None:
    """``rounds`` timings of the policy network's own update at the preset's batch, 1 and 2 threads."""
    config = SACConfig.preset(s.sac_preset)
    obs_dim = STATE_DIM + len(resolve_tasks(s.tasks))
    replay = filled_replay(obs_dim, 4)

    def actor(o: int, a: int) -> torch.nn.Module:
        return get_builder(s.policy).make_policy(EnvSpec(o, a), ModularNetConfig()).network

    for _ in range(rounds):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            rate = measure_updates_per_s(
                config=config, actor_factory=actor, obs_dim=obs_dim, seconds=s.sac_seconds, replay=replay
            )["updates_per_s"]
            into.setdefault(f"threads_{threads}", []).append(rate)
    torch.set_num_threads(1)


def policy_figures(s: BenchSettings, runs: dict[str, list[float]]) -> dict:
    return {
        "name": s.policy,
        "batch_size": SACConfig.preset(s.sac_preset).batch_size,
        "updates_per_s": {threads: round(max(values), 1) for threads, values in runs.items()},
        "rounds": {threads: [round(r, 1) for r in values] for threads, values in runs.items()},
    }


def sac_figures(s: BenchSettings, policy_runs: dict[str, list[float]]) -> dict:
    """The SAC comparison on the MLP network, and the policy network's update (for the bound)."""
    comparison = side_by_side(s.sb3_python, s.sac_batches, (1, 2), s.sac_seconds, s.rounds, s.sac_preset)
    figures = {
        "network": comparison["network"],
        "updates_per_s": comparison["ours"],
        "rounds": comparison["ours_rounds"],
        "policy": policy_figures(s, policy_runs),
        "gpu": torch.cuda.is_available(),
    }
    if "sb3" in comparison:
        ratios = comparison["ratio"]
        values = [r for per_threads in ratios.values() for r in per_threads.values()]
        figures |= {
            "sb3_updates_per_s": comparison["sb3"],
            "sb3_rounds": comparison["sb3_rounds"],
            "to_sb3": {**ratios, "min": min(values), "max": max(values)},
        }
    return figures


def fleet(s: BenchSettings) -> dict:
    """``modec up``'s default shape for ``fleet_steps`` steps per actor, learning by SAC (the seed's
    protocol: the bound it is held to is SAC's serial update rate); its summary's figures."""
    from services.commands.up import UpSettings, run_up

    folder = s.out / "fleet"
    shutil.rmtree(folder, ignore_errors=True)  # the bench's own scratch run, made anew each time
    up = UpSettings(
        run_id=f"bench-{int(time.time())}",
        out=folder,
        steps=s.fleet_steps,
        devices=s.devices,
        tasks=s.tasks,
        policy=s.policy,
        sac_preset=s.sac_preset,
        seed=s.seed,
        learning="sac",
        obs_norm=False,
        cut_after_success=None,
    )
    code = run_up(up)
    summary = json.loads((folder / "summary.json").read_text())
    if code != 0:
        raise ModecError(f"the fleet run failed ({summary.get('status')}); see {folder / 'logs'}")
    actors, learner = summary["actors"], summary["learner"]
    rates = [a["env_steps_per_s"] for a in actors]
    reach = weight_reach_ms(
        learner["weight_published_at_by_version"], [a["weight_applied_at_by_version"] for a in actors]
    )
    update_s = learner["updates"] / learner["updates_per_s"] if learner["updates_per_s"] else 0.0
    return {
        "actors": len(actors),
        "devices": s.devices,
        "steps_per_actor": s.fleet_steps,
        "steps_per_s": round(sum(rates), 1),
        "steps_per_s_per_actor": round(float(np.mean(rates)), 1),
        "credit_wait_fraction": round(
            float(np.mean([a["credit_wait_s"] / max(a["stepping_s"], 1e-9) for a in actors])), 3
        ),
        "learner_updates_per_s": learner["updates_per_s"],  # update time only
        "learner_busy_fraction": round(update_s / learner["elapsed_s"], 3) if learner["elapsed_s"] else 0.0,
        "replay_ratio": learner["replay_ratio"],
        "transport_latency_ms": learner["transport_latency_ms"],
        # the first 5 s of arrivals left out (modec.learning.ingest.WARMUP_S): every process starting at once
        "transport_latency_after_warmup_ms": learner.get("transport_latency_after_warmup_ms"),
        "collect_to_replay_ms": learner.get("collect_to_replay_ms"),
        "transition_msgs_per_s": learner.get("transition_msgs_per_s", 0.0),
        "transitions_lost": summary.get("transitions_lost"),
        "weight_reach_all_ms": {
            "p50": round(float(np.percentile(reach, 50)), 3) if reach else None,
            "p99": round(float(np.percentile(reach, 99)), 3) if reach else None,
            "versions": len(reach),
        },
        "learner_updates": learner["updates"],
        "folder": str(folder),
    }


def bound(raw: dict, sac: dict, replay_ratio: float) -> dict:
    """What the isolated costs allow on this machine's cores: each env step costs one raw actor
    step plus ``replay_ratio`` one-thread updates of CPU time, spread over every core; and what a
    learner that runs one update at a time allows (it cannot use more than one core's time)."""
    cores = len(os.sched_getaffinity(0))
    step_ms = raw["ms_per_step"]
    update_ms = 1e3 / sac["policy"]["updates_per_s"]["threads_1"]
    steps_per_s = cores / ((step_ms + replay_ratio * update_ms) / 1e3)
    serial = min(steps_per_s, 1e3 / (replay_ratio * update_ms))
    return {
        "cores": cores,
        "step_ms": step_ms,
        "update_ms": round(update_ms, 3),
        "replay_ratio": replay_ratio,
        "steps_per_s": round(steps_per_s, 1),
        "serial_learner_steps_per_s": round(serial, 1),
    }


def weight_reach_ms(published: dict[str, float], applied: list[dict[str, float]]) -> list[float]:
    """Per published version v: ms until every actor runs v or a newer version.

    An actor that skips v (a newer one arrived first) is reached when it applies that newer one.
    Versions that some actor never got to (the run ended first) are left out.
    """
    per_actor = [sorted((int(v), t) for v, t in a.items()) for a in applied]
    reach = []
    for version, published_at in sorted((int(v), t) for v, t in published.items()):
        times = [next((t for v, t in actor if v >= version), None) for actor in per_actor]
        if version > 0 and all(t is not None for t in times):
            reach.append(max(0.0, (max(times) - published_at) * 1e3))
    return reach


def lookup(result: dict, key: str) -> float | None:
    value: object = result
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return value if isinstance(value, int | float) else None


def goals(result: dict) -> dict[str, dict]:
    """Each goal's value, target and whether it is met (None: not measured in this run)."""
    out = {}
    for key, (comparison, target) in GOALS.items():
        value = lookup(result, key)
        met = None if value is None else (value >= target if comparison == ">=" else value <= target)
        if key == "fleet.weight_reach_all_ms.p99" and met is not None:
            met = met and result["fleet"]["weight_reach_all_ms"]["versions"] >= MIN_WEIGHT_VERSIONS
        out[key] = {"value": value, "goal": f"{comparison} {target:g}", "met": met}
    out["sac.gpu"] = {"value": result["sac"]["gpu"], "goal": "measured on a GPU where there is one", "met": None}
    return out


def run_bench(s: BenchSettings) -> int:
    s.out.mkdir(parents=True, exist_ok=True)
    if s.load:
        from services.bench.load import load_table, run_load

        result = run_load(s.out, s.nominal_s, s.load_s, s.load_factor, s.load_streams, s.tasks, s.load_flow_control)
        print(load_table(result))
        print(f"written: {s.out / 'load.json'}")
        return 0 if result["load"]["lost"] == 0 else 1
    # The isolated costs bracket the fleet: ``rounds`` before it and one after, the fastest kept
    # (this machine's speed drifts by 20% and more within minutes).
    raw_runs: dict[str, list[float]] = {}
    policy_runs: dict[str, list[float]] = {}
    raw_rounds(s, s.rounds, raw_runs)
    policy_update_rounds(s, s.rounds, policy_runs)
    sac = sac_figures(s, policy_runs)
    from services.bench.transport import run_pair
    from services.process import free_ports

    ports = free_ports("127.0.0.1", 2)
    transport = {
        "flat_out": run_pair(f"tcp/127.0.0.1:{ports[0]}", s.transport_messages, None, s.transition_batch),
        "paced": run_pair(
            f"tcp/127.0.0.1:{ports[1]}", s.transport_messages // 2, s.transport_rate_hz, s.transition_batch
        ),
    }
    fleet_figures = fleet(s)
    raw_rounds(s, 1, raw_runs)
    policy_update_rounds(s, 1, policy_runs)
    raw = raw_figures(s, raw_runs)
    sac["policy"] = policy_figures(s, policy_runs)
    limits = bound(raw, sac, SACConfig.preset(s.sac_preset).replay_ratio)
    fleet_figures["bound"] = limits
    fleet_figures["to_bound"] = round(fleet_figures["steps_per_s"] / limits["steps_per_s"], 3)
    fleet_figures["to_serial_learner_bound"] = round(
        fleet_figures["steps_per_s"] / limits["serial_learner_steps_per_s"], 3
    )
    result = {
        "raw": raw,
        "sac": sac,
        "fleet": fleet_figures,
        "transport": transport,
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    result["goals"] = goals(result)
    write_json_atomic(s.out / "bench.json", result)
    print(table(result))
    print(goals_table(result["goals"]))
    print(f"written: {s.out / 'bench.json'}")
    return 0


def table(r: dict) -> str:
    f, w, b = r["fleet"], r["fleet"]["weight_reach_all_ms"], r["fleet"]["bound"]
    raw, sac, transport = r["raw"], r["sac"], r["transport"]
    collect = f["collect_to_replay_ms"] or {"p50": None, "p99": None}
    steady = f["transport_latency_after_warmup_ms"] or {"p50": None, "p99": None}
    rows = [
        (f"raw env steps/s, 1 process ({raw['policy']}: env + policy + charge)", raw["steps_per_s"]),
        ("bare Meta-World env steps/s, same tasks", raw["metaworld_steps_per_s"]),
        ("raw / Meta-World (raw.to_metaworld)", raw["to_metaworld"]),
        (
            f"fleet env steps/s, {f['actors']} actors ({','.join(f['devices'])}) + learner + evaluator",
            f["steps_per_s"],
        ),
        (
            f"bound: {b['cores']} cores / ({b['step_ms']} ms step + {b['replay_ratio']:g} x "
            f"{b['update_ms']} ms update)",
            b["steps_per_s"],
        ),
        ("fleet / bound (fleet.to_bound)", f["to_bound"]),
        (
            f"bound of a one-update-at-a-time learner (1e3 / ({b['replay_ratio']:g} x update ms))",
            b["serial_learner_steps_per_s"],
        ),
        ("fleet / that bound", f["to_serial_learner_bound"]),
        (
            "learner updates/s in the fleet (update time only), busy fraction",
            f"{f['learner_updates_per_s']}, {f['learner_busy_fraction']}",
        ),
        ("actors' time waiting for credits", f["credit_wait_fraction"]),
        (
            "transition publish-to-receive p50 / p99 (ms)",
            f"{f['transport_latency_ms']['p50']} / {f['transport_latency_ms']['p99']}",
        ),
        (
            "the same after the first 5 s of arrivals p50 / p99 (ms)",
            f"{steady['p50']} / {steady['p99']}",
        ),
        ("transition collect-to-replay p50 / p99 (ms, batching wait included)", f"{collect['p50']} / {collect['p99']}"),
        ("weight version reaches every actor p50 / p99 (ms)", f"{w['p50']} / {w['p99']} ({w['versions']} versions)"),
        ("transitions lost", f["transitions_lost"]),
        (
            f"2-process transport, {transport['flat_out']['bytes_per_msg']} B messages, flat out (msgs/s)",
            f"{transport['flat_out']['msgs_per_s']} "
            f"({transport['flat_out']['received']}/{transport['flat_out']['sent']} received)",
        ),
        (
            f"2-process transport at {transport['paced']['msgs_per_s']:.0f} msgs/s: latency p50 / p99 (ms)",
            f"{transport['paced']['latency_ms']['p50']} / {transport['paced']['latency_ms']['p99']}",
        ),
    ]
    policy = sac["policy"]
    for threads, rate in policy["updates_per_s"].items():
        rows.append(
            (
                f"SAC updates/s, {policy['name']} network, batch {policy['batch_size']}, {threads.replace('_', ' ')}",
                rate,
            )
        )
    for batch, per_threads in sac["updates_per_s"].items():
        for threads, rate in per_threads.items():
            label = f"SAC updates/s, MLP [256, 256], {batch.replace('_', ' ')}, {threads.replace('_', ' ')}"
            if "sb3_updates_per_s" in sac:
                sb3 = sac["sb3_updates_per_s"][batch][threads]
                rows.append((f"{label}: ours / SB3", f"{rate} / {sb3} = {sac['to_sb3'][batch][threads]}x"))
            else:
                rows.append((label, rate))
    width = max(len(k) for k, _ in rows)
    return "\n".join(["| figure | value |", "|---|---|"] + [f"| {k:<{width}} | {v} |" for k, v in rows])


def goals_table(goals: dict[str, dict]) -> str:
    def verdict(met: bool | None) -> str:
        return "not measured" if met is None else ("met" if met else "NOT met")

    rows = [f"| {key} | {g['value']} | {g['goal']} | {verdict(g['met'])} |" for key, g in goals.items()]
    return "\n".join(["| goal | value | target | |", "|---|---|---|---|", *rows])
