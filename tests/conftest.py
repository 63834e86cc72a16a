"""Shared fixtures: free loopback ports, Zenoh peers, and Rerun/Mesa state kept out of $HOME."""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Iterator

# OpenMP threads that wait for work sleep instead of spinning (read once, when torch loads: before its
# import). The suite must pass on 2 cores with one of them busy with another process; there a
# spinning thread of a 2-thread torch op fights that process for its core and the op waits for it:
# SimCLR's ResNet-18 took 67 s for 20 steps instead of 13 (measured here; modec.sac.bench says the
# same of SAC's updates). The services' processes (and modec up's children) inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest
import torch
from torch import nn

from modec.wire.transport import ZenohTransport, zenoh_config
from services.process import free_ports as up_free_ports


@pytest.fixture(autouse=True, scope="session")
def _private_dirs(tmp_path_factory: pytest.TempPathFactory) -> None:
    home = tmp_path_factory.mktemp("xdg")
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME"):
        os.environ[var] = str(home)
    os.environ["MESA_SHADER_CACHE_DIR"] = str(home / "mesa")


def free_ports(n: int) -> list[int]:
    return up_free_ports("127.0.0.1", n)


@pytest.fixture
def zenoh_mesh() -> Iterator[Callable[[int], list[ZenohTransport]]]:
    """``mesh(n)``: n Zenoh peers on loopback, multicast off, each connected to the earlier ones."""
    opened: list[ZenohTransport] = []

    def mesh(n: int) -> list[ZenohTransport]:
        endpoints = [f"tcp/127.0.0.1:{p}" for p in free_ports(n)]
        for i in range(n):
            opened.append(ZenohTransport(zenoh_config("peer", listen=[endpoints[i]], connect=endpoints[:i])))
        return opened[-n:]

    try:
        yield mesh
    finally:
        for transport in reversed(opened):
            transport.close()


def wait_until(predicate: Callable[[], bool], timeout: float, interval: float = 0.02) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` seconds pass; return its last value."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


class TinyActor(nn.Module):
    """A minimal ``obs -> (mean, log_std)`` actor for SAC and weights tests."""

    def __init__(self, obs_dim: int, action_dim: int, hidden: int = 32) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, action_dim)
        self.log_std = nn.Linear(hidden, action_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.trunk(obs)
        return self.mean(features), self.log_std(features).clamp(-5.0, 2.0)


class Running:
    """A service's ``run(stop)`` on a thread, its result or exception kept."""

    def __init__(self, service) -> None:
        self.stop = threading.Event()
        self.result: dict | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(service,), daemon=True)
        self.thread.start()

    def _run(self, service) -> None:
        try:
            self.result = service.run(self.stop)
        except BaseException as exc:  # handed to the test thread
            self.error = exc

    def finish(self, timeout: float = 60.0) -> dict:
        self.stop.set()
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "service did not stop"
        if self.error is not None:
            raise self.error
        assert self.result is not None
        return self.result


@pytest.fixture(scope="session")
def mined(tmp_path_factory: pytest.TempPathFactory):  # -> (folder, manifest)
    """A small real frame set (tests/shared/encoders/frames_plan.py), mined once per session."""
    from modec.encoders.frames import mine
    from tests.shared.encoders.frames_plan import PLAN

    folder = tmp_path_factory.mktemp("frames") / "set"
    return folder, mine(PLAN, folder, workers=2)


@pytest.fixture(scope="session")
def frame_set(mined):  # -> modec.encoders.frames.FrameSet
    from modec.encoders.frames import FrameSet

    return FrameSet.load(mined[0])
