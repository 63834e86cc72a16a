"""Transport benchmark: TransitionBatch messages between two processes over Zenoh on loopback.

The receiver runs as a child process (``python -m services.bench.transport``) so the two
ends do not share an interpreter. Figures: messages/s when the sender publishes as fast as BLOCK
lets it, and publish-to-receive latency at a paced rate.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np

from modec.errors import ModecError
from modec.policies import EnvSpec, get_builder
from modec.topology import ModularNetConfig
from modec.wire.codec import decode, encode
from modec.wire.keys import Keys
from modec.wire.models import TransitionBatch
from modec.wire.transport import ZenohTransport, zenoh_config

KEYS = Keys("bench-transport")


def make_batch(n: int, seq: int, obs_dim: int = 49) -> TransitionBatch:
    """A static-policy batch of ``n`` random rows (the shape the fleet sends with 10 tasks)."""
    rng = np.random.default_rng(seq)
    spec = get_builder("static").spec(EnvSpec(obs_dim), ModularNetConfig())
    columns = spec.allocate(n)
    for array in columns.values():
        if array.dtype.kind == "f":
            array[...] = rng.standard_normal(array.shape)
    columns["env_step"][:] = np.arange(seq * n, (seq + 1) * n)
    return TransitionBatch(
        actor_id="bench",
        incarnation="bench",
        device="orin",
        policy="static",
        seq=seq,
        sent_at=time.time(),
        columns=columns,
    )


def receive(endpoint: str, count: int) -> dict:
    """Child side: take ``count`` messages, then report latencies and rate."""
    with ZenohTransport(zenoh_config("peer", listen=[endpoint])) as transport:
        sub = transport.subscribe(KEYS.transitions("bench"))
        token = transport.announce(KEYS.alive("bench", "receiver"))
        print("ready", flush=True)
        samples = []
        while len(samples) < count:
            sample = sub.get(timeout=30)
            if sample is None:
                break
            samples.append(sample)
        token.close()
    latencies = [(s.received_at - decode(s.payload, TransitionBatch).sent_at) * 1e3 for s in samples]
    span = samples[-1].received_at - samples[0].received_at if len(samples) > 1 else 0.0
    return {
        "received": len(samples),
        "msgs_per_s": round((len(samples) - 1) / span, 1) if span > 0 else 0.0,
        "latency_ms": {
            "p50": round(float(np.percentile(latencies, 50)), 3),
            "p99": round(float(np.percentile(latencies, 99)), 3),
        }
        if latencies
        else None,
        "bytes_per_msg": len(samples[0].payload) if samples else 0,
    }


def run_pair(endpoint: str, count: int, rate_hz: float | None, batch: int) -> dict:
    """Start a receiver child, publish ``count`` batches (paced at ``rate_hz`` or flat out)."""
    child = subprocess.Popen(
        [sys.executable, "-m", "services.bench.transport", endpoint, str(count)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        if child.stdout is None or child.stdout.readline().strip() != "ready":
            raise ModecError("the transport benchmark's receiver did not start")
        with ZenohTransport(zenoh_config("peer", listen=[], connect=[endpoint])) as transport:
            deadline = time.monotonic() + 30
            while not transport.alive(KEYS.alive("bench", "receiver"), timeout=0.5):
                if time.monotonic() > deadline:
                    raise ModecError("the transport benchmark's receiver never appeared")
            payloads = [encode(make_batch(batch, i)) for i in range(min(count, 64))]
            start = time.monotonic()
            for i in range(count):
                if rate_hz:
                    wait = start + i / rate_hz - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                # fresh sent_at per message; re-encoding costs ~0.1 ms so only paced runs pay it
                payload = encode(make_batch(batch, i)) if rate_hz else payloads[i % len(payloads)]
                transport.put(KEYS.transitions("bench"), payload)
            out, _ = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
    result = json.loads(out)
    result["sent"] = count
    if not rate_hz:
        result.pop("latency_ms")  # payloads were encoded ahead of time: their sent_at is stale
    return result


if __name__ == "__main__":
    print(json.dumps(receive(sys.argv[1], int(sys.argv[2]))), flush=True)
