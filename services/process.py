"""Process plumbing shared by the commands that start services as child processes (``modec up``,
``modec eval``, ``modec clfd stream``, the benchmarks): free ports, spawning a child that dies with
its parent, stopping children, and waiting by polling.

A child runs ``python -m services.cli <command> <settings as options>`` with the roots of this
checkout first on ``PYTHONPATH``, its output in its own log file. ``modec up`` starts its
services from a fork server instead (:func:`spawn` with ``fork=True``): one process that imported
torch, Meta-World, MuJoCo, Zenoh and Rerun once forks each service, so that six processes starting
together on two cores do not each pay 6 to 20 s of imports (issue 24). The child is the same
command, in the same kind of session, with the same log file and exit code.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import multiprocessing.process
import os
import random
import runpy
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from pydantic_settings import BaseSettings

from modec.sources import to_argv

log = logging.getLogger("modec.process")


EPHEMERAL_RANGE_FILE = Path("/proc/sys/net/ipv4/ip_local_port_range")
LISTEN_FLOOR = 10_000  # below: the ports services are configured on by convention


def listen_port_range(ephemeral_file: Path = EPHEMERAL_RANGE_FILE) -> range:
    """Where :func:`free_ports` picks: outside the kernel's ephemeral range (Linux's, else 49152 to
    65535, the IANA one), below it from :data:`LISTEN_FLOOR`, else above it; an empty range where
    neither leaves 1,000 ports (the kernel then chooses, inside it). The kernel gives every outgoing
    connection a local port from the ephemeral range, so a port picked there that is free now may be
    a Zenoh connection's before the child that is to listen on it starts (two ``modec up`` runs at
    once, as ``--jobs 2`` runs them, met "Address already in use" on every restart of a learner)."""
    try:
        low, high = (int(x) for x in ephemeral_file.read_text().split()[:2])
    except (OSError, ValueError):
        low, high = 49152, 65535
    if low - LISTEN_FLOOR >= 1000:
        return range(LISTEN_FLOOR, low)
    if 65535 - high >= 1000:
        return range(high + 1, 65536)
    log.warning(
        "the ephemeral port range %d to %d (%s) leaves no room for listening ports: the kernel picks them, "
        "and two runs at once may meet 'Address already in use'",
        low,
        high,
        ephemeral_file,
    )
    return range(0)


def free_ports(host: str, n: int, ports: range | None = None) -> list[int]:
    """``n`` distinct TCP ports free on ``host`` right now, drawn at random from ``ports``
    (:func:`listen_port_range` by default): a port that stays free until its listener starts,
    unless another program picks the same one meanwhile (1 in 22,000 a port here)."""
    ports = listen_port_range() if ports is None else ports
    if not ports:
        return _kernel_ports(host, n)
    draw = random.SystemRandom()
    picked: list[int] = []
    for _ in range(max(100, 20 * n)):
        if len(picked) == n:
            break
        port = draw.choice(ports)
        if port not in picked and _bindable(host, port):
            picked.append(port)
    if len(picked) < n:
        raise OSError(f"found only {len(picked)} of {n} free TCP ports on {host} in {ports.start} to {ports.stop - 1}")
    return picked


def _bindable(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False  # in use
    return True


def _kernel_ports(host: str, n: int) -> list[int]:
    sockets = []
    try:
        for _ in range(n):
            s = socket.socket()
            sockets.append(s)
            s.bind((host, 0))
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it


def die_with_parent() -> None:  # runs in the child before exec: no orphans if the parent dies
    _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


FORK_PRELOAD = [
    # what the services import, once, in the fork server (each service forks with them loaded)
    "torch",
    "torch._dynamo",  # the first optimiser imports it (4 s here)
    "numpy",
    "mujoco",
    "gymnasium",
    "metaworld",
    "metaworld.policies",
    "zenoh",
    "rerun",
    "rerun.blueprint",
    "services.cli",
    "services.actor.main",
    "services.actor.evaluator",
    "services.learner.main",
    "services.budget.main",
    "modec.policies.modec.learning",
]


class ForkedProcess:
    """A child of the fork server, behind the part of :class:`subprocess.Popen` the commands use
    (``pid``, ``poll``, ``wait``, ``returncode``, ``send_signal``, ``terminate``, ``kill``)."""

    def __init__(self, process: multiprocessing.process.BaseProcess) -> None:
        self._process = process
        self.pid: int = process.pid  # type: ignore[assignment]

    @property
    def returncode(self) -> int | None:
        return self._process.exitcode

    def poll(self) -> int | None:
        return self._process.exitcode  # reads the fork server's report when there is one

    def wait(self, timeout: float | None = None) -> int:
        self._process.join(timeout)
        code = self._process.exitcode
        if code is None:
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
        return code

    def send_signal(self, signum: int) -> None:
        if self._process.exitcode is None:
            with contextlib.suppress(ProcessLookupError):  # it ended meanwhile
                os.kill(self.pid, signum)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


_FORK_CONTEXT: Any = None


def _fork_context() -> Any:
    """multiprocessing's fork server (started once, by exec: it inherits no threads), preloaded."""
    global _FORK_CONTEXT
    if _FORK_CONTEXT is None:
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(FORK_PRELOAD)
        _FORK_CONTEXT = context
    return _FORK_CONTEXT


def _forked_main(argv: list[str], log_path: str, environment: dict[str, str]) -> None:
    """The fork server's child: a session of its own, killed with its parent, output to its log."""
    os.setsid()
    die_with_parent()
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    log_fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    os.environ.clear()
    os.environ.update(environment)
    sys.argv = ["services.cli", *argv]  # as `python -m services.cli ...` (already imported: no cost)
    runpy.run_module("services.cli", run_name="__main__", alter_sys=True)


@dataclass
class Child:
    """One child process, the file its output goes to, and when it started."""

    name: str
    role: str
    process: subprocess.Popen | ForkedProcess
    log_path: Path
    log_file: IO[str]
    restart: int = 0  # 0 for the first process under this name
    started_at: float = field(default_factory=time.monotonic)

    def tail(self, lines: int = 20) -> str:
        if not self.log_file.closed:
            self.log_file.flush()
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])


def child_environment() -> dict[str, str]:
    """This process's environment, with the roots of the code it runs first on PYTHONPATH.

    A child then imports the same checkout as its parent, whichever checkout an editable install
    happens to point at.
    """
    import modec
    import services

    roots = [str(Path(p.__file__).resolve().parents[1]) for p in (modec, services)]
    inherited = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys([*roots, *inherited]))}


def spawn(
    name: str,
    role: str,
    command: Sequence[str],
    settings: BaseSettings,
    log_path: Path,
    restart: int = 0,
    fork: bool = False,
) -> Child:
    """Start ``modec <command...> <settings>`` as a child named ``name``, in its own session (a
    Ctrl-C reaches only the parent, which stops the children in order), killed with its parent.
    ``fork``: forked by the fork server, with the services' imports done (see the module)."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = log_path.open("w")
    if fork:
        argv = [*command, *to_argv(settings)]
        forked = _fork_context().Process(
            target=_forked_main, args=(argv, str(log_path), child_environment()), name=name, daemon=True
        )
        forked.start()
        return Child(name, role, ForkedProcess(forked), log_path, log_file, restart)
    process = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *command, *to_argv(settings)],
        env=child_environment(),
        stdout=log_file,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=die_with_parent,
    )
    return Child(name, role, process, log_path, log_file, restart)


def stop_children(children: Sequence[Child], timeout: float = 60.0) -> None:
    """SIGTERM every child still running, wait up to ``timeout`` for all together, then kill the ones left."""
    targets = [c for c in children if c.process.poll() is None]
    for child in targets:
        child.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for child in targets:
        try:
            child.process.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s; killing it", child.name, timeout)
            child.process.kill()
            child.process.wait()


def wait_until(predicate: Callable[[], bool], timeout: float, interval: float = 0.1) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


__all__ = [
    "FORK_PRELOAD",
    "Child",
    "ForkedProcess",
    "child_environment",
    "die_with_parent",
    "free_ports",
    "spawn",
    "stop_children",
    "wait_until",
]
