"""services.process: a child forked by the fork server is the same command as a fresh interpreter
(its exit code, its log, its session) and is stopped and killed like one."""

from __future__ import annotations

import os
import signal
import socket
from pathlib import Path

import pytest
from conftest import wait_until

from services.commands.router import RouterSettings
from services.commands.summarize import SummarizeSettings
from services.process import LISTEN_FLOOR, free_ports, listen_port_range, spawn


@pytest.mark.parametrize("fork", [True, False])
def test_a_child_exits_with_its_commands_code_and_leaves_its_output_in_its_log(tmp_path: Path, fork: bool) -> None:
    not_a_run = tmp_path / "empty"
    not_a_run.mkdir()
    child = spawn(
        "summarize", "summarize", ["summarize"], SummarizeSettings(out=not_a_run), tmp_path / "s.log", fork=fork
    )
    assert child.process.wait(120) == 2  # a bad setting: exit code 2, the message in the log
    assert child.process.poll() == 2 and child.process.returncode == 2
    assert "has no parts/ folder" in child.log_path.read_text()


def test_a_forked_service_runs_in_its_own_session_and_stops_on_sigterm_or_sigkill(tmp_path: Path) -> None:
    ports = free_ports("127.0.0.1", 2)
    routers = [
        spawn(
            f"router-{p}",
            "router",
            ["router"],
            RouterSettings(listen=[f"tcp/127.0.0.1:{p}"]),
            tmp_path / f"{p}.log",
            fork=True,
        )
        for p in ports
    ]
    for router in routers:
        assert wait_until(lambda r=router: "listening" in r.log_path.read_text().lower(), timeout=120), router.tail()
        assert router.process.poll() is None
        assert os.getsid(router.process.pid) == router.process.pid  # a session of its own: Ctrl-C reaches only modec up
        assert router.process.pid != os.getpid()
    routers[0].process.send_signal(signal.SIGTERM)
    assert routers[0].process.wait(60) == 0  # its own SIGTERM handler: a clean stop
    routers[1].process.kill()
    assert routers[1].process.wait(60) == -signal.SIGKILL


def test_listening_ports_are_picked_below_the_kernels_ephemeral_range(tmp_path: Path) -> None:
    """Outgoing connections take their local ports from the ephemeral range: a listening port
    picked there may be taken by one before its listener starts."""
    ephemeral = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    ports = free_ports("127.0.0.1", 50)
    assert len(set(ports)) == 50 and all(LISTEN_FLOOR <= p < ephemeral for p in ports)
    for port in ports[:5]:  # free: each can be listened on
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))
            s.listen()
    (tmp_path / "range").write_text("20000\t60999\n")
    assert listen_port_range(tmp_path / "range") == range(LISTEN_FLOOR, 20000)
    assert listen_port_range(tmp_path / "missing") == range(LISTEN_FLOOR, 49152)  # IANA's, where there is no file
    (tmp_path / "range").write_text("10500 60999\n")  # no room below: above
    assert listen_port_range(tmp_path / "range") == range(61000, 65536)
    (tmp_path / "range").write_text("1024 65000\n")  # none either side: the kernel picks
    assert listen_port_range(tmp_path / "range") == range(0)
    assert len(set(free_ports("127.0.0.1", 3, range(0)))) == 3


def test_a_port_in_use_is_never_picked() -> None:
    with socket.socket() as held:
        held.bind(("127.0.0.1", free_ports("127.0.0.1", 1)[0]))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(OSError, match=f"found only 0 of 1 free TCP ports on 127.0.0.1 in {port} to {port}"):
            free_ports("127.0.0.1", 1, range(port, port + 1))
