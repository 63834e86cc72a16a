"""``modec bench``: the system's speed figures, printed as a table and written to bench.json.

* raw env steps/s of one process (env + policy forward + latency charge, no transport);
* fleet steps/s with N actor processes and the learner running (``modec up`` without flow
  control: collection capacity), and the ratio fleet-per-process / raw;
* transition publish-to-receive latency p50/p99 and messages/s: as the learner measured them in
  the fleet run, and between two bare processes (flat out for messages/s, paced for latency);
* the time for a weight version to reach every actor;
* learner SAC updates/s at the configured batch size (update only, random minibatches).
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from pydantic import Field
from pydantic_settings import SettingsConfigDict

from modec.devices import get_profile
from modec.envs import STATE_DIM, MultiTaskEnv, resolve_tasks
from modec.errors import ModecError
from modec.files import write_json_atomic
from modec.policies import EnvSpec, get_builder
from modec.policies.networks import ModularNetConfig
from modec.rollout import Rollout
from modec.sac.bench import measure_updates_per_s
from modec.sac.config import SACConfig
from modec.settings import CommandSettings, PolicyName, SacPreset, TaskSet


class BenchSettings(CommandSettings):
    """What to measure and for how long."""

    model_config = SettingsConfigDict(env_prefix="MODEC_BENCH_")

    out: Path = Field(default=Path("runs/bench"), description="folder for bench.json and the fleet run")
    tasks: TaskSet = Field(default="seed10", description="task set")
    policy: PolicyName = Field(default="static", description="policy to run")
    raw_steps: int = Field(default=3000, ge=100, description="steps of the single-process measurement")
    actors: int = Field(default=2, ge=1, description="actor processes in the fleet measurement")
    fleet_steps: int = Field(default=3000, ge=100, description="env steps per actor in the fleet measurement")
    sac_preset: SacPreset = Field(default="small", description="SAC preset (batch size) for the learner figures")
    sac_seconds: float = Field(default=5.0, gt=0, description="how long to time SAC updates")
    seed: int = Field(default=0, ge=0, description="seed")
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


def raw_steps_per_s(s: BenchSettings) -> dict[str, float]:
    torch.set_num_threads(1)
    names = resolve_tasks(s.tasks)
    env = MultiTaskEnv(names, range(len(names)), seed=s.seed)
    device = get_profile("orin")
    policy = get_builder(s.policy).make_policy(EnvSpec(env.obs_dim, env.action_dim), ModularNetConfig())
    rollout = Rollout(env, policy, device, seed=s.seed)
    env.build_all()  # build every task's simulator before timing
    for _ in range(200):
        rollout.step(12.0, 0)
    start = time.perf_counter()
    for _ in range(s.raw_steps):
        rollout.step(12.0, 0)
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps_per_s": round(s.raw_steps / elapsed, 1), "steps": s.raw_steps}


def fleet(s: BenchSettings) -> dict:
    from services.up import UpSettings, run_up

    folder = s.out / "fleet"
    shutil.rmtree(folder, ignore_errors=True)  # the bench's own scratch run, made anew each time
    up = UpSettings(
        run_id=f"bench-{int(time.time())}",
        out=folder,
        steps=s.fleet_steps,
        devices=["orin"] * s.actors,
        tasks=s.tasks,
        policy=s.policy,
        sac_preset=s.sac_preset,
        flow_control=False,
        rerun=False,
        seed=s.seed,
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
    return {
        "actors": len(actors),
        "steps_per_s_total": round(sum(rates), 1),
        "steps_per_s_per_actor": round(float(np.mean(rates)), 1),
        "transport_latency_ms": learner["transport_latency_ms"],
        "transition_msgs_per_s": learner.get("transition_msgs_per_s", 0.0),
        "transitions_lost": summary.get("transitions_lost"),
        "weight_reach_all_ms": {
            "p50": round(float(np.percentile(reach, 50)), 3) if reach else None,
            "p99": round(float(np.percentile(reach, 99)), 3) if reach else None,
            "versions": len(reach),
        },
        "learner_updates_during_fleet": learner["updates"],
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


def run_bench(s: BenchSettings) -> int:
    s.out.mkdir(parents=True, exist_ok=True)
    if s.load:
        from services.bench_load import load_table, run_load

        result = run_load(s.out, s.nominal_s, s.load_s, s.load_factor, s.load_streams, s.tasks, s.load_flow_control)
        print(load_table(result))
        print(f"written: {s.out / 'load.json'}")
        return 0 if result["load"]["lost"] == 0 else 1
    raw = raw_steps_per_s(s)
    config = SACConfig.preset(s.sac_preset)
    names = resolve_tasks(s.tasks)
    obs_dim = STATE_DIM + len(names)

    def actor(o: int, a: int) -> torch.nn.Module:
        return get_builder(s.policy).make_policy(EnvSpec(o, a), ModularNetConfig()).network

    sac = {}
    for threads in (1, 2):
        torch.set_num_threads(threads)
        sac[f"threads_{threads}"] = measure_updates_per_s(
            config=config, actor_factory=actor, obs_dim=obs_dim, seconds=s.sac_seconds
        )
    from services.bench_transport import run_pair
    from services.up import free_ports

    ports = free_ports("127.0.0.1", 2)
    transport = {
        "flat_out": run_pair(f"tcp/127.0.0.1:{ports[0]}", s.transport_messages, None, s.transition_batch),
        "paced": run_pair(
            f"tcp/127.0.0.1:{ports[1]}", s.transport_messages // 2, s.transport_rate_hz, s.transition_batch
        ),
    }
    fleet_figures = fleet(s)
    result = {
        "raw": raw,
        "fleet": fleet_figures,
        "transport": transport,
        "fleet_to_raw_per_process": round(fleet_figures["steps_per_s_per_actor"] / raw["steps_per_s"], 3),
        "sac": {"preset": s.sac_preset, "batch_size": config.batch_size, **sac},
        "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json_atomic(s.out / "bench.json", result)
    print(table(result))
    print(f"written: {s.out / 'bench.json'}")
    return 0


def s_rate(r: dict) -> str:
    return f"{r['transport']['paced']['msgs_per_s']:.0f}"


def table(r: dict) -> str:
    f, w = r["fleet"], r["fleet"]["weight_reach_all_ms"]
    rows = [
        ("raw env steps/s, 1 process (env + policy + charge)", r["raw"]["steps_per_s"]),
        (f"fleet env steps/s, {f['actors']} actors + learner, total", f["steps_per_s_total"]),
        ("fleet env steps/s per actor", f["steps_per_s_per_actor"]),
        ("fleet per actor / raw", r["fleet_to_raw_per_process"]),
        (
            "transition publish-to-receive p50 / p99 (ms)",
            f"{f['transport_latency_ms']['p50']} / {f['transport_latency_ms']['p99']}",
        ),
        ("fleet transition messages/s at the learner", f["transition_msgs_per_s"]),
        ("transitions lost", f["transitions_lost"]),
        (
            f"2-process transport, {r['transport']['flat_out']['bytes_per_msg']} B messages, flat out (msgs/s)",
            f"{r['transport']['flat_out']['msgs_per_s']} ({r['transport']['flat_out']['received']}/"
            f"{r['transport']['flat_out']['sent']} received)",
        ),
        (
            f"2-process transport at {s_rate(r)} msgs/s: latency p50 / p99 (ms)",
            f"{r['transport']['paced']['latency_ms']['p50']} / {r['transport']['paced']['latency_ms']['p99']}",
        ),
        (
            "weight version reaches every actor p50 / p99 (ms)",
            f"{w['p50']} / {w['p99']} ({w['versions']} versions)",
        ),
    ]
    for threads, figures in ((k, v) for k, v in r["sac"].items() if k.startswith("threads_")):
        rows.append(
            (
                f"SAC updates/s, batch {r['sac']['batch_size']}, {threads.split('_')[1]} thread(s)",
                round(figures["updates_per_s"], 1),
            )
        )
    width = max(len(k) for k, _ in rows)
    return "\n".join(["| figure | value |", "|---|---|"] + [f"| {k:<{width}} | {v} |" for k, v in rows])
