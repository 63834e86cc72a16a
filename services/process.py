"""Process plumbing shared by the commands that start services as child processes (``modec up``,
``modec eval``, ``modec clfd stream``, the benchmarks): free ports, spawning a child that dies with
its parent, stopping children, and waiting by polling.

A child runs ``python -m services.cli <command> <settings as options>`` with the roots of this
checkout first on ``PYTHONPATH``, its output in its own log file.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from pydantic_settings import BaseSettings

from modec.sources import to_argv

log = logging.getLogger("modec.process")


def free_ports(host: str, n: int) -> list[int]:
    """``n`` distinct TCP ports free on ``host`` right now."""
    sockets = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind((host, 0))
            sockets.append(s)
        return [s.getsockname()[1] for s in sockets]
    finally:
        for s in sockets:
            s.close()


_PRCTL = ctypes.CDLL(None, use_errno=True).prctl  # resolved here: the child only calls it


def die_with_parent() -> None:  # runs in the child before exec: no orphans if the parent dies
    _PRCTL(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    """One child process, the file its output goes to, and when it started."""

    name: str
    role: str
    process: subprocess.Popen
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
    name: str, role: str, command: Sequence[str], settings: BaseSettings, log_path: Path, restart: int = 0
) -> Child:
    """Start ``modec <command...> <settings>`` as a child named ``name``, in its own session (a
    Ctrl-C reaches only the parent, which stops the children in order), killed with its parent."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = log_path.open("w")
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


__all__ = ["Child", "child_environment", "die_with_parent", "free_ports", "spawn", "stop_children", "wait_until"]
