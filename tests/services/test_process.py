"""services.process: a child forked by the fork server is the same command as a fresh interpreter
(its exit code, its log, its session) and is stopped and killed like one."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from conftest import wait_until

from services.commands.router import RouterSettings
from services.commands.summarize import SummarizeSettings
from services.process import free_ports, spawn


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
