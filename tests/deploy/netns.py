"""Test hosts in network namespaces, and the small programs the router tests run on them.

:class:`Network` makes namespaces (one per emulated host, unique names per run), joins them with
veth pairs on a private subnet, rate-limits a link with ``tc``'s tbf, starts programs inside
them (``ip netns exec``) and removes it all on ``close``. Delay and cuts come from :func:`relay`,
a TCP relay of the tests' own (this kernel has no ``netem``). Nothing here touches the host's
own network: every address lives inside the namespaces or on their loopback.

Programs (the tests start them with :data:`PROGRAM`; each prints one line per event, flushed):

* ``relay LISTEN TARGET [DELAY_MS]``: forward TCP from ``LISTEN`` to ``TARGET`` (``host:port``),
  each chunk delivered ``DELAY_MS`` after it arrived, in order. Commands on stdin:
  ``delay MS``; ``cut S`` (close every connection, refuse new ones for S seconds; prints
  ``cut N`` then ``open``).
* ``pub ENDPOINT KEY RATE_HZ SIZE``: a Zenoh client putting numbered, timestamped messages of
  SIZE bytes (RATE_HZ 0: flat out).
* ``sub ENDPOINT KEY``: a Zenoh client printing, every 0.1 s, a JSON line of what arrived:
  messages and bytes so far, the last sequence number, the median latency of the interval.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import statistics
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
PROGRAM = [sys.executable, str(Path(__file__).resolve())]
MODEC = [sys.executable, "-m", "services.cli"]
ENV = {**os.environ, "PYTHONPATH": f"{ROOT / 'shared'}{os.pathsep}{ROOT}", "PYTHONUNBUFFERED": "1"}
HEADER = struct.Struct("<qd")  # sequence number, unix time sent


# ---------------------------------------------------------------------------- processes


class Program:
    """A child process whose output lines are collected as they come (stdout and stderr)."""

    def __init__(self, argv: Sequence[str]) -> None:
        self.argv = list(argv)
        self.proc = subprocess.Popen(
            self.argv,
            cwd=ROOT,
            env=ENV,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def wait_for(self, predicate: Callable[[list[str]], bool], timeout: float, what: str) -> None:
        """Poll the output until ``predicate(lines)`` holds; AssertionError naming ``what`` otherwise."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(list(self.lines)):
                return
            if not self.alive():
                break
            time.sleep(0.05)
        if predicate(list(self.lines)):
            return
        tail = "\n".join(self.lines[-15:])
        raise AssertionError(f"{what}: not within {timeout:g} s ({self.argv[-4:]}, rc {self.proc.poll()}):\n{tail}")

    def contains(self, text: str) -> int:
        return sum(text in line for line in self.lines)

    def kill(self) -> None:
        """SIGKILL, as a crash."""
        self.proc.kill()
        self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, SIGKILL after ``timeout``; the exit status."""
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._reader.join(5)
        return self.proc.returncode


def sub_stats(program: Program) -> list[dict]:
    """The JSON lines a ``sub`` program printed."""
    return [json.loads(line) for line in list(program.lines) if line.startswith("{")]


# ---------------------------------------------------------------------------- namespaces


class NetnsUnavailable(Exception):
    """Namespaces cannot be made here (not root, or no iproute2)."""


def ip(*args: str) -> str:
    result = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if result.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {result.stderr.strip()}")
    return result.stdout


def tc(*args: str) -> str:
    result = subprocess.run(["tc", *args], capture_output=True, text=True, timeout=30)
    if result.returncode != 0:
        raise RuntimeError(f"tc {' '.join(args)}: {result.stderr.strip()}")
    return result.stdout


@dataclass
class Host:
    """One emulated host: a network namespace."""

    ns: str

    def argv(self, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns, *argv]


@dataclass
class Network:
    """Namespaces, veth links and the programs started in them; ``close`` removes everything."""

    tag: str = field(default_factory=lambda: f"modec-{os.getpid()}-{secrets.token_hex(3)}")
    hosts: list[Host] = field(default_factory=list)
    programs: list[Program] = field(default_factory=list)
    links: int = 0

    def host(self, name: str) -> Host:
        ns = f"{self.tag}-{name}"
        try:
            ip("netns", "add", ns)
        except FileNotFoundError as exc:
            raise NetnsUnavailable("no `ip` command (iproute2) to make network namespaces") from exc
        except RuntimeError as exc:
            text = str(exc).lower()
            if "permission denied" in text or "operation not permitted" in text:
                raise NetnsUnavailable(f"`ip netns add` is not permitted here (needs root): {exc}") from exc
            raise
        host = Host(ns)
        self.hosts.append(host)
        ip("-n", ns, "link", "set", "lo", "up")
        return host

    def link(self, a: Host, b: Host) -> tuple[str, str, str]:
        """A veth pair between ``a`` and ``b`` on its own /24: (a's address, b's address, a's device)."""
        self.links += 1
        n = self.links
        dev_a, dev_b = f"veth{n}a", f"veth{n}b"  # names only need to be unique inside a namespace
        addr_a, addr_b = f"10.199.{n}.2", f"10.199.{n}.1"
        ip("-n", a.ns, "link", "add", dev_a, "type", "veth", "peer", "name", dev_b, "netns", b.ns)
        ip("-n", a.ns, "addr", "add", f"{addr_a}/24", "dev", dev_a)
        ip("-n", b.ns, "addr", "add", f"{addr_b}/24", "dev", dev_b)
        ip("-n", a.ns, "link", "set", dev_a, "up")
        ip("-n", b.ns, "link", "set", dev_b, "up")
        return addr_a, addr_b, dev_a

    def rate_limit(self, host: Host, dev: str, rate: str, burst: str = "32kb", latency: str = "200ms") -> None:
        """Egress of ``dev`` in ``host`` through a token bucket of ``rate`` (tc tbf)."""
        tbf = ["tbf", "rate", rate, "burst", burst, "latency", latency]
        tc("-n", host.ns, "qdisc", "replace", "dev", dev, "root", *tbf)

    def unlimit(self, host: Host, dev: str) -> None:
        """Back to the default qdisc (harmless when none was set)."""
        subprocess.run(["tc", "-n", host.ns, "qdisc", "del", "dev", dev, "root"], capture_output=True, timeout=30)

    def run(self, host: Host | None, argv: Sequence[str]) -> Program:
        """``argv`` inside ``host`` (None: this namespace), stopped by ``close``."""
        program = Program(host.argv(argv) if host is not None else argv)
        self.programs.append(program)
        return program

    def close(self) -> None:
        for program in reversed(self.programs):
            program.stop(timeout=5)
        for host in reversed(self.hosts):
            subprocess.run(["ip", "netns", "del", host.ns], capture_output=True, timeout=30)
        self.hosts.clear()


# ---------------------------------------------------------------------------- relay


@dataclass
class RelayState:
    delay_s: float
    cut_until: float = 0.0
    connections: set[tuple[asyncio.StreamWriter, asyncio.StreamWriter]] = field(default_factory=set)


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, state: RelayState) -> None:
    """Copy ``reader`` to ``writer``, each chunk held until ``delay_s`` after it arrived."""
    loop = asyncio.get_running_loop()
    chunks: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(maxsize=64)  # bounded: backpressure holds

    async def deliver() -> None:
        while True:
            due, data = await chunks.get()
            if not data:
                return
            if due > loop.time():
                await asyncio.sleep(due - loop.time())
            writer.write(data)
            await writer.drain()

    delivering = asyncio.create_task(deliver())
    try:
        while data := await reader.read(65536):
            await chunks.put((loop.time() + state.delay_s, data))
        await chunks.put((0.0, b""))
        await delivering
    finally:
        delivering.cancel()


async def _relay(listen: str, target: str, state: RelayState) -> None:
    loop = asyncio.get_running_loop()
    target_host, target_port = target.rsplit(":", 1)

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if loop.time() < state.cut_until:
            writer.transport.abort()  # the link is down: refused as a reset
            return
        try:
            up_reader, up_writer = await asyncio.open_connection(target_host, int(target_port))
        except OSError:
            writer.transport.abort()
            return
        pair = (writer, up_writer)
        state.connections.add(pair)
        pumps = [asyncio.create_task(_pump(r, w, state)) for r, w in ((reader, up_writer), (up_reader, writer))]
        await asyncio.wait(pumps, return_when=asyncio.FIRST_COMPLETED)
        for task in pumps:
            task.cancel()
        state.connections.discard(pair)
        writer.transport.abort()
        up_writer.transport.abort()

    def command(line: str) -> None:
        name, _, value = line.strip().partition(" ")
        if name == "delay":
            state.delay_s = float(value) / 1e3
            print(f"delay {value}", flush=True)
        elif name == "cut":
            state.cut_until = loop.time() + float(value)
            cut = list(state.connections)
            for pair in cut:
                for writer in pair:
                    writer.transport.abort()
            print(f"cut {len(cut)}", flush=True)
            loop.call_later(float(value), lambda: print("open", flush=True))

    def read_commands() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(command, line)
        loop.call_soon_threadsafe(stopped.set)

    stopped = asyncio.Event()
    host, port = listen.rsplit(":", 1)
    server = await asyncio.start_server(handle, host, int(port))
    threading.Thread(target=read_commands, daemon=True).start()
    print(f"ready {listen} -> {target}", flush=True)
    async with server:
        await stopped.wait()


def relay(listen: str, target: str, delay_ms: float = 0.0) -> None:
    asyncio.run(_relay(listen, target, RelayState(delay_ms / 1e3)))


# ---------------------------------------------------------------------------- Zenoh clients


def client_config(endpoint: str) -> Any:
    """The project's client config, shared memory off: emulated hosts share this machine's /dev/shm,
    and Zenoh would pass messages of 3 KB and more through it instead of over the link."""
    from modec.wire.transport import zenoh_config

    config = zenoh_config("client", connect=[endpoint])
    config.insert_json5("transport/shared_memory/enabled", "false")
    return config


def pub(endpoint: str, key: str, rate_hz: float, size: int) -> None:
    from modec.wire.transport import ZenohTransport

    padding = bytes(max(0, size - HEADER.size))
    with ZenohTransport(client_config(endpoint)) as transport:
        print("ready", flush=True)
        seq, start = 0, time.monotonic()
        while True:
            transport.put(key, HEADER.pack(seq, time.time()) + padding)
            seq += 1
            if rate_hz > 0:
                time.sleep(max(0.0, start + seq / rate_hz - time.monotonic()))


def sub(endpoint: str, key: str) -> None:
    from modec.wire.transport import ZenohTransport

    with ZenohTransport(client_config(endpoint)) as transport:
        subscription = transport.subscribe(key)
        print("ready", flush=True)
        n = received = 0
        last_seq = -1
        while True:
            time.sleep(0.1)
            latencies = []
            for sample in subscription.drain():
                seq, sent = HEADER.unpack_from(sample.payload)
                latencies.append((sample.received_at - sent) * 1e3)
                n, received, last_seq = n + 1, received + len(sample.payload), seq
            lat = round(statistics.median(latencies), 2) if latencies else None
            line = {"t": time.time(), "n": n, "bytes": received, "seq": last_seq, "got": len(latencies), "lat_ms": lat}
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    name, *args = sys.argv[1:]
    if name == "relay":
        relay(args[0], args[1], float(args[2]) if len(args) > 2 else 0.0)
    elif name == "pub":
        pub(args[0], args[1], float(args[2]), int(args[3]))
    elif name == "sub":
        sub(args[0], args[1])
    else:
        raise SystemExit(f"unknown program {name!r}: relay, pub or sub")
