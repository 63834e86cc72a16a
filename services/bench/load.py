"""``modec bench --load``: a live learner under ten times the nominal transition rate.

1. Nominal: the default ``modec up`` (its devices, policy and preset) for ``--nominal-s``; the
   rate is the slope of the learner's received transitions over the second half of that window,
   read from its summary part (rewritten every 2 s).
2. Load: a fresh learner process with the same defaults, and in this process synthetic actor
   streams (``--load-streams``) that publish well-formed transition batches of the learner's own
   spec at ``--load-factor`` x nominal for ``--load-s``, as real actors do without flow control:
   every batch is held until acknowledged and resent go-back-N when no acknowledgement comes;
   a stream whose unacknowledged rows reach the actors' bound waits (that is back-pressure).

Reported: offered and accepted rates, transitions lost (sent less what the learner holds: 0),
what back-pressure looked like (the learner's queue high-water mark and drops, the streams'
waits and resends), and the peak RSS of every process, sampled each second; and, once the replay
buffer is full, how much the learner's RSS grew from then to the end.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil

from modec.acting.outbox import Outbox, outbox_capacity
from modec.errors import ModecError
from modec.files import read_json, write_json_atomic
from modec.policies import EnvSpec, get_builder
from modec.sources import to_argv
from modec.topology import ModularNetConfig
from modec.wire.codec import decode_or_none, encode
from modec.wire.keys import Keys
from modec.wire.models import ActorStats, Credits, TransitionBatch
from modec.wire.transport import ZenohTransport, zenoh_config
from services.learner.settings import LearnerSettings

BATCH = 64


class PeakRss:
    """Peak resident memory of a process tree, sampled on each ``sample`` call."""

    def __init__(self) -> None:
        self.peak_mb: dict[str, float] = {}
        self.series: dict[str, list[tuple[float, float]]] = {}

    def sample(self, processes: dict[str, psutil.Process]) -> None:
        now = time.monotonic()
        for name, process in processes.items():
            try:
                rss = process.memory_info().rss / 2**20
            except psutil.Error:
                continue
            self.peak_mb[name] = round(max(self.peak_mb.get(name, 0.0), rss), 1)
            self.series.setdefault(name, []).append((now, rss))


def _tree(root: psutil.Process) -> dict[str, psutil.Process]:
    """``modec up`` and its children, named by their role and id."""
    named = {"up": root}
    for child in root.children(recursive=True):
        try:
            args = child.cmdline()
        except psutil.Error:
            continue
        if "services.cli" in args:
            role = args[args.index("services.cli") + 1]
            ident = next((args[i + 1] for i, a in enumerate(args) if a == "--actor-id"), "main")
            named[f"{role}-{ident}" if role == "actor" else role] = child
    return named


def nominal_rate(out: Path, seconds: float, extra: list[str]) -> dict:
    """The default ``modec up``'s transitions/s at its learner, and its processes' peak RSS."""
    folder = out / "nominal"
    command = [sys.executable, "-m", "services.cli", "up", "--out", str(folder), "--steps", "10000000", "--no-rerun"]
    process = subprocess.Popen([*command, *extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rss, points = PeakRss(), []
    started = time.monotonic()
    try:
        root = psutil.Process(process.pid)
        while time.monotonic() - started < seconds:
            time.sleep(1.0)
            if process.poll() is not None:
                raise ModecError(f"the nominal modec up exited with {process.returncode}; see {folder / 'logs'}")
            rss.sample(_tree(root))
            part = read_json(folder / "parts" / "learner-main.json")
            if isinstance(part, dict):
                points.append((time.monotonic() - started, part["transitions_received"]))
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(120)
    flowing = [(t, n) for t, n in points if n > 0]  # from the first transitions on (start-up left out)
    half = [(t, n) for t, n in flowing if flowing and t >= (flowing[0][0] + flowing[-1][0]) / 2]
    rate = (half[-1][1] - half[0][1]) / (half[-1][0] - half[0][0]) if len(half) >= 2 else 0.0
    if rate <= 0:
        raise ModecError(f"the nominal run's learner received too little in {seconds:g} s; give a longer --nominal-s")
    return {"transitions_per_s": round(rate, 1), "seconds": seconds, "peak_rss_mb": rss.peak_mb}


class Stream:
    """One synthetic actor incarnation: numbered batches, held until acknowledged."""

    def __init__(self, actor_id: str, columns: dict[str, np.ndarray], capacity_rows: int) -> None:
        self.actor_id, self.incarnation = actor_id, secrets.token_hex(4)
        self.columns = columns
        self.outbox = Outbox(capacity_rows, resend_after_s=5.0)
        self.seq = 0
        self.sent = 0
        self.granted = 0
        self.waits = 0  # batches not offered: the outbox was full
        self.credit_waits = 0  # batches not offered: beyond the learner's grant

    def stats(self) -> bytes:
        """What a real actor reports: the learner grants credits to the streams it hears from."""
        return encode(
            ActorStats(
                actor_id=self.actor_id,
                incarnation=self.incarnation,
                device="orin",
                env_step=self.sent,
                target_env_steps=10**12,
                episodes=0,
                transitions_sent=self.sent,
                deadline_misses=0,
                budget_default_steps=0,
                policy_version=0,
                success_rate=0.0,
            )
        )

    def batch(self) -> bytes:
        columns = dict(self.columns)
        columns["env_step"] = np.arange(self.seq * BATCH, (self.seq + 1) * BATCH, dtype=np.int64)
        batch = TransitionBatch(
            actor_id=self.actor_id,
            incarnation=self.incarnation,
            device="orin",
            policy="static",
            seq=self.seq,
            resend_from=min(self.outbox.resend_from, self.seq),
            sent_at=time.time(),
            columns=columns,
        )
        self.seq += 1
        return encode(batch)


def synthetic_columns(tasks: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One batch of transitions that fit the static policy's spec (random, finite, well-formed)."""
    env = EnvSpec.of_tasks(tasks)
    spec = get_builder("static").spec(env, ModularNetConfig())
    columns = spec.allocate(BATCH)
    for array in columns.values():
        if array.dtype.kind == "f":
            array[...] = rng.standard_normal(array.shape).astype(array.dtype)
    columns["constraint_ms"][:] = 12.0
    columns["action"][:] = np.clip(columns["action"], -1, 1)
    columns["task_id"][:] = rng.integers(0, env.obs_dim - 39, BATCH)
    columns["terminated"][:] = False
    columns["policy_version"][:] = 0
    return columns


def load_run(
    out: Path, rate: float, seconds: float, streams: int, tasks: str, offline_steps: int, flow_control: bool
) -> dict:
    """A learner process under ``rate`` transitions/s from ``streams`` synthetic actors (which
    keep to the learner's credits with ``flow_control``, as real actors do by default)."""
    from services.process import free_ports

    folder = out / "load"
    run_id = f"load-{secrets.token_hex(3)}"
    learner_port, own_port = free_ports("127.0.0.1", 2)
    learner_endpoint, own_endpoint = f"tcp/127.0.0.1:{learner_port}", f"tcp/127.0.0.1:{own_port}"
    settings = LearnerSettings(
        run_id=run_id, out=folder, rerun=False, tasks=tasks, resume=False, zenoh={"listen": [learner_endpoint]}
    )
    command = [sys.executable, "-m", "services.cli", "learner", *to_argv(settings)]
    folder.mkdir(parents=True, exist_ok=True)
    log_file = (folder / "learner.log").open("w")
    learner = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT)
    keys = Keys(run_id)
    rng = np.random.default_rng(0)
    columns = synthetic_columns(tasks, rng)
    capacity = outbox_capacity(offline_steps)
    rss = PeakRss()
    me = psutil.Process(os.getpid())
    full_at: float | None = None
    try:
        with ZenohTransport(zenoh_config("peer", listen=[own_endpoint], connect=[learner_endpoint])) as transport:
            credits = transport.subscribe(f"{keys.prefix}/learner/credits/*", maxsize=1 << 16)
            deadline = time.monotonic() + 120
            while not transport.alive(keys.alive("learner", "main"), timeout=0.5):
                if time.monotonic() > deadline or learner.poll() is not None:
                    raise ModecError(f"the learner did not come up; see {folder / 'learner.log'}")
            fleet = [Stream(f"load-{i}", columns, capacity) for i in range(streams)]
            by_id = {(s.actor_id, s.incarnation): s for s in fleet}
            for stream in fleet:
                transport.put(keys.actor_stats(stream.actor_id), stream.stats())
            started = last_sample = time.monotonic()
            offered = 0
            while (now := time.monotonic()) - started < seconds:
                for sample in credits.drain():
                    c = decode_or_none(sample.payload, Credits, sample.key)
                    if c is not None and (stream := by_id.get((c.actor_id, c.incarnation))) is not None:
                        stream.outbox.ack(c.acked_seq)
                        stream.granted = max(stream.granted, c.granted_env_steps)
                due = int(rate * (now - started) / BATCH) - offered  # batches behind the schedule
                for _ in range(max(0, due)):
                    stream = fleet[offered % streams]
                    offered += 1
                    if flow_control and stream.sent + BATCH > stream.granted:
                        stream.credit_waits += 1
                        continue
                    if stream.outbox.rows + BATCH > capacity:
                        stream.waits += 1
                        continue
                    payload = stream.batch()
                    transport.put(keys.transitions(stream.actor_id), payload)
                    stream.outbox.add(stream.seq - 1, BATCH, payload)
                    stream.sent += BATCH
                for stream in fleet:
                    if stream.outbox.due():
                        stream.outbox.resend(lambda p, a=stream.actor_id: transport.put(keys.transitions(a), p))
                if now - last_sample >= 1.0:
                    for stream in fleet:
                        transport.put(keys.actor_stats(stream.actor_id), stream.stats())
                    rss.sample({"learner": psutil.Process(learner.pid), "load": me})
                    part = read_json(folder / "parts" / "learner-main.json")
                    if (
                        full_at is None
                        and isinstance(part, dict)
                        and part.get("replay_size", 0) >= part.get("replay_capacity", float("inf"))
                    ):
                        full_at = now
                    last_sample = now
                time.sleep(0.002)
            sending_s = time.monotonic() - started
            # let the learner persist and acknowledge the rest, resending what it dropped
            deadline = time.monotonic() + 120
            while any(len(s.outbox) for s in fleet) and time.monotonic() < deadline:
                for sample in credits.drain():
                    c = decode_or_none(sample.payload, Credits, sample.key)
                    if c is not None and (stream := by_id.get((c.actor_id, c.incarnation))) is not None:
                        stream.outbox.ack(c.acked_seq)
                for stream in fleet:
                    if stream.outbox.due():
                        stream.outbox.resend(lambda p, a=stream.actor_id: transport.put(keys.transitions(a), p))
                time.sleep(0.05)
            rss.sample({"learner": psutil.Process(learner.pid), "load": me})
            credits.close()
    finally:
        learner.send_signal(signal.SIGTERM)
        learner.wait(120)
        log_file.close()
    summary = json.loads((folder / "parts" / "learner-main.json").read_text())
    sent = sum(s.sent for s in fleet)
    received = summary["transitions_received"]
    growth = None
    if full_at is not None:
        series = [(t, m) for t, m in rss.series["learner"] if t >= full_at]
        if len(series) >= 2:
            growth = {
                "from_mb": round(series[0][1], 1),
                "to_mb": round(series[-1][1], 1),
                "seconds": round(series[-1][0] - series[0][0], 1),
                "percent": round(100 * (series[-1][1] / series[0][1] - 1), 2),
            }
    return {
        "streams": streams,
        "flow_control": flow_control,
        "seconds": round(sending_s, 1),
        "offered_per_s": round(rate, 1),
        "sent_per_s": round(sent / sending_s, 1),
        "sent": sent,
        "accepted": received,
        "lost": sent - received,
        "unacknowledged_at_end": sum(s.outbox.rows for s in fleet),
        "back_pressure": {
            "learner_queue": summary["transition_queue"],
            "learner_duplicates_dropped": summary["duplicates_dropped"],
            "learner_out_of_order_dropped": summary["out_of_order_batches_dropped"],
            "streams_waited_batches": sum(s.waits for s in fleet),
            "streams_held_by_credits_batches": sum(s.credit_waits for s in fleet),
            "streams_resent_batches": sum(s.outbox.resends for s in fleet),
        },
        "learner_updates": summary["updates"],
        "learner_updates_due": summary["updates_due"],
        "replay_size": summary["replay_size"],
        "replay_full_rss_growth": growth,
        "peak_rss_mb": rss.peak_mb,
        "duplicates_stored": summary["replay_log"].get("duplicates_stored"),
    }


def run_load(
    out: Path, nominal_s: float, load_s: float, factor: float, streams: int, tasks: str, flow_control: bool
) -> dict:
    nominal = nominal_rate(out, nominal_s, ["--tasks", tasks])
    rate = factor * nominal["transitions_per_s"]
    load = load_run(out, rate, load_s, streams, tasks, offline_steps=2000, flow_control=flow_control)
    result = {"nominal": nominal, "factor": factor, "load": load, "measured_at": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_json_atomic(out / "load.json", result)
    return result


def load_table(r: dict) -> str:
    n, lo, bp = r["nominal"], r["load"], r["load"]["back_pressure"]
    growth = lo["replay_full_rss_growth"]
    rows = [
        (f"nominal transitions/s at the learner (default modec up, {n['seconds']:g} s)", n["transitions_per_s"]),
        (
            f"offered: {r['factor']:g} x nominal, {lo['streams']} streams "
            f"({'keeping to' if lo['flow_control'] else 'ignoring'} the credits), {lo['seconds']:g} s",
            lo["offered_per_s"],
        ),
        ("sent transitions/s (new, not resends)", lo["sent_per_s"]),
        ("sent / accepted by the learner / lost", f"{lo['sent']} / {lo['accepted']} / {lo['lost']}"),
        ("duplicates stored", lo["duplicates_stored"]),
        (
            "learner queue: capacity / high water / dropped (resent)",
            "{capacity} / {high_water} / {dropped}".format(**bp["learner_queue"]),
        ),
        (
            "batches held back: no credit / outbox full; resent",
            f"{bp['streams_held_by_credits_batches']} / {bp['streams_waited_batches']}; {bp['streams_resent_batches']}",
        ),
        (
            "learner updates done / due at its replay ratio (training behind) / replay size",
            f"{lo['learner_updates']} / {lo['learner_updates_due']} / {lo['replay_size']}",
        ),
        (
            "learner RSS from replay full to the end",
            f"{growth['from_mb']} -> {growth['to_mb']} MB in {growth['seconds']} s ({growth['percent']}%)"
            if growth
            else "replay not full during the load",
        ),
    ]
    rows += [(f"peak RSS nominal {name} (MB)", mb) for name, mb in sorted(n["peak_rss_mb"].items())]
    rows += [(f"peak RSS load {name} (MB)", mb) for name, mb in sorted(lo["peak_rss_mb"].items())]
    width = max(len(k) for k, _ in rows)
    return "\n".join(["| figure | value |", "|---|---|"] + [f"| {k:<{width}} | {v} |" for k, v in rows])
