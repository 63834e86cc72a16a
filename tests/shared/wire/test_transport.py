"""Tests for modec.wire.transport: key matching, the in-memory bus and real Zenoh peers on loopback."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

import pytest
from conftest import free_ports

from modec.errors import ConfigError, TransportError
from modec.wire.transport import (
    MemoryBus,
    MemoryTransport,
    Subscription,
    ZenohTransport,
    key_matches,
    zenoh_config,
)

T = TypeVar("T")
TIMEOUT_S = 30.0  # what must arrive does well before; generous for a slow, busy machine


def wait_for(probe: Callable[[], T], timeout: float = TIMEOUT_S, what: str = "condition") -> T:
    """Poll ``probe`` until it returns something truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = probe()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)


# --- key_matches -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("expr", "key", "matches"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/b/c", "a/b", False),
        ("a/b", "a/b/c", False),
        ("a/b/c", "a/b/d", False),
        ("a/*/c", "a/b/c", True),
        ("a/*/c", "a/b/x/c", False),
        ("a/*/c", "a/c", False),
        ("a/*", "a/b", True),
        ("a/*", "a", False),
        ("a/**", "a", True),
        ("a/**", "a/b", True),
        ("a/**", "a/b/c/d", True),
        ("a/**", "b/a", False),
        ("a/**/d", "a/d", True),
        ("a/**/d", "a/b/c/d", True),
        ("a/**/d", "a/b/c/e", False),
        ("**", "anything/at/all", True),
        ("modec/r/actor/*/transitions", "modec/r/actor/orin-0/transitions", True),
        ("modec/r/actor/*/transitions", "modec/r/actor/orin-0/stats", False),
    ],
)
def test_key_matches(expr: str, key: str, matches: bool) -> None:
    assert key_matches(expr, key) is matches


# --- MemoryTransport ---------------------------------------------------------------------------


@pytest.fixture
def memory_pair() -> Iterator[tuple[MemoryTransport, MemoryTransport]]:
    bus = MemoryBus()
    a, b = MemoryTransport(bus), MemoryTransport(bus)
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def test_memory_put_reaches_matching_subscriptions_only(memory_pair) -> None:
    a, b = memory_pair
    wild, exact, other = b.subscribe("x/*/t"), b.subscribe("x/1/t"), b.subscribe("y/**")
    a.put("x/1/t", b"one")
    a.put("x/2/t", bytearray(b"two"))
    got = [(s.key, s.payload) for s in wild.drain()]
    assert got == [("x/1/t", b"one"), ("x/2/t", b"two")]
    assert all(isinstance(p, bytes) for _, p in got)
    sample = exact.get(timeout=0)
    assert sample is not None and (sample.key, sample.payload) == ("x/1/t", b"one")
    assert sample.received_at > 0
    assert exact.get(timeout=0) is None
    assert other.drain() == []


def test_memory_subscription_close_stops_delivery(memory_pair) -> None:
    a, b = memory_pair
    sub = b.subscribe("k")
    a.put("k", b"1")
    sub.close()
    a.put("k", b"2")
    assert [s.payload for s in sub.drain()] == [b"1"]


def test_memory_delivery_keeps_order(memory_pair) -> None:
    a, b = memory_pair
    sub = b.subscribe("k/**")
    for i in range(500):
        a.put(f"k/{i % 3}", i.to_bytes(2, "big"))
    assert [int.from_bytes(s.payload, "big") for s in sub.drain()] == list(range(500))


def test_subscription_get_times_out_and_drain_respects_limit() -> None:
    sub = Subscription()
    start = time.monotonic()
    assert sub.get(timeout=0.05) is None
    assert time.monotonic() - start >= 0.04
    bus = MemoryBus()
    t = MemoryTransport(bus)
    sub = t.subscribe("k")
    for i in range(5):
        t.put("k", bytes([i]))
    assert [s.payload for s in sub.drain(limit=3)] == [b"\0", b"\1", b"\2"]
    assert [s.payload for s in sub.drain()] == [b"\3", b"\4"]


def test_memory_serve_and_request(memory_pair) -> None:
    a, b = memory_pair
    calls: list[tuple[str, bytes]] = []

    def handler(key: str, payload: bytes) -> bytes | None:
        calls.append((key, payload))
        return None if payload == b"silent" else b"reply:" + payload

    served = b.serve("svc/*", handler)
    assert a.request_sync("svc/1", b"ping", timeout=1.0) == [b"reply:ping"]
    assert a.request_sync("svc/1", b"silent", timeout=1.0) == []
    assert a.request_sync("other", b"ping", timeout=1.0) == []
    replies: list[bytes] = []
    a.request("svc/2", b"async", replies.append, timeout=1.0)
    assert replies == [b"reply:async"]
    assert calls == [("svc/1", b"ping"), ("svc/1", b"silent"), ("svc/2", b"async")]
    served.close()
    assert a.request_sync("svc/1", b"ping", timeout=1.0) == []
    served.close()  # closing twice is harmless


def test_memory_announce_and_alive(memory_pair) -> None:
    a, b = memory_pair
    token = b.announce("run/alive/actor/orin-0")
    learner = b.announce("run/alive/learner/0")
    assert a.alive("run/alive/**") == {"run/alive/actor/orin-0", "run/alive/learner/0"}
    assert a.alive("run/alive/actor/*") == {"run/alive/actor/orin-0"}
    token.close()
    assert a.alive("run/alive/**") == {"run/alive/learner/0"}
    learner.close()
    assert a.alive("run/alive/**") == set()


def test_separate_buses_are_isolated() -> None:
    a, b = MemoryTransport(MemoryBus()), MemoryTransport(MemoryBus())
    sub = b.subscribe("k")
    a.put("k", b"x")
    assert sub.drain() == []


# --- zenoh_config --------------------------------------------------------------------------------


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "localhost", ""])
def test_zenoh_config_rejects_a_bad_endpoint(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="endpoint"):
        zenoh_config(listen=[endpoint])
    with pytest.raises(ConfigError, match="endpoint"):
        zenoh_config(connect=[endpoint])


@pytest.mark.parametrize("endpoint", ["tcp/", "/x"])
def test_zenoh_config_rejects_an_unparsable_locator(endpoint: str) -> None:
    with pytest.raises(ConfigError, match="invalid Zenoh configuration"):
        zenoh_config(connect=[endpoint])


@pytest.mark.parametrize("endpoint", ["tcp/not an address", "tcp/127.0.0.1:99999", "nope/1.2.3.4:5"])
def test_opening_on_an_unusable_endpoint_is_a_transport_error(endpoint: str) -> None:
    with pytest.raises(TransportError, match="could not open"):
        ZenohTransport(zenoh_config(listen=[endpoint]))


def test_zenoh_config_builds_for_every_mode() -> None:
    for mode in ("peer", "client", "router"):
        assert zenoh_config(mode, connect=["tcp/127.0.0.1:7447"]) is not None


# --- ZenohTransport: two real peers on loopback -------------------------------------------------


@pytest.fixture
def zenoh_pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    first = ZenohTransport(zenoh_config("peer", listen=[endpoint]))
    try:
        second = ZenohTransport(zenoh_config("peer", connect=[endpoint]))
        try:
            yield first, second
        finally:
            second.close()
    finally:
        first.close()


def connected_subscription(sender: ZenohTransport, receiver: ZenohTransport, prefix: str) -> Subscription:
    """A subscription on ``prefix/**`` at ``receiver`` that ``sender``'s puts are known to reach.

    Zenoh propagates subscriber declarations asynchronously; a put before that is not delivered.
    """
    sub = receiver.subscribe(f"{prefix}/**")

    def probe() -> bool:
        sender.put(f"{prefix}/probe", b"probe")
        return sub.get(timeout=0.05) is not None

    wait_for(probe, what="the subscription to reach the sender")
    return sub


def test_zenoh_2000_messages_of_1kb_arrive_in_order(zenoh_pair) -> None:
    sender, receiver = zenoh_pair
    sub = connected_subscription(sender, receiver, "test/stream")
    n, body = 2000, bytes(range(256)) * 4
    for i in range(n):
        sender.put("test/stream/data", i.to_bytes(4, "big") + body[4:])
    received: list[bytes] = []

    def collect() -> bool:
        received.extend(s.payload for s in sub.drain() if s.key == "test/stream/data")
        return len(received) >= n

    wait_for(collect, what=f"{n} messages")
    assert [int.from_bytes(p[:4], "big") for p in received] == list(range(n))
    assert all(len(p) == 1024 and p[4:] == body[4:] for p in received)


def test_zenoh_subscription_matches_wildcards_and_reports_the_key(zenoh_pair) -> None:
    sender, receiver = zenoh_pair
    sub = connected_subscription(sender, receiver, "test/wild")
    sender.put("test/wild/actor/orin-0/transitions", b"payload")
    sample = wait_for(lambda: next((s for s in sub.drain() if "actor" in s.key), None), what="sample")
    assert sample.key == "test/wild/actor/orin-0/transitions" and sample.payload == b"payload"
    assert sample.received_at == pytest.approx(time.time(), abs=30)


def test_zenoh_queryable_replies(zenoh_pair) -> None:
    server, client = zenoh_pair
    seen: list[tuple[str, bytes]] = []

    def handler(key: str, payload: bytes) -> bytes | None:
        seen.append((key, payload))
        if payload == b"boom":
            raise RuntimeError("handler bug")
        return None if payload == b"silent" else b"v7:" + payload

    served = server.serve("test/query/weights", handler)
    try:
        replies = wait_for(
            lambda: client.request_sync("test/query/weights", b"latest", timeout=1.0),
            what="a reply",
        )
        assert replies == [b"v7:latest"]
        assert client.request_sync("test/query/weights", b"silent", timeout=0.5) == []
        # a handler that raises gives no reply and the queryable keeps serving
        assert client.request_sync("test/query/weights", b"boom", timeout=0.5) == []
        assert client.request_sync("test/query/weights", b"again", timeout=TIMEOUT_S) == [b"v7:again"]
        replies_q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        client.request("test/query/weights", b"async", replies_q.put, timeout=TIMEOUT_S)
        assert replies_q.get(timeout=TIMEOUT_S) == b"v7:async"
        assert ("test/query/weights", b"latest") in seen
    finally:
        served.close()


def test_zenoh_liveliness_token_visible_then_gone(zenoh_pair) -> None:
    first, second = zenoh_pair
    key = "test/alive/actor/orin-0"
    token = second.announce(key)
    try:
        wait_for(lambda: key in first.alive("test/alive/**", timeout=0.5), what="the token")
        assert first.alive("test/alive/learner/*", timeout=0.5) == set()
    finally:
        token.close()
    wait_for(lambda: key not in first.alive("test/alive/**", timeout=0.5), what="the token to go")


def test_zenoh_liveliness_token_gone_after_session_close() -> None:
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    watcher = ZenohTransport(zenoh_config("peer", listen=[endpoint]))
    try:
        with ZenohTransport(zenoh_config("peer", connect=[endpoint])) as actor:
            token = actor.announce("test/alive/actor/nano-0")  # kept: a dropped token is undeclared
            wait_for(lambda: watcher.alive("test/alive/**", timeout=0.5), what="the token")
        wait_for(lambda: not watcher.alive("test/alive/**", timeout=0.5), what="the token to go")
        del token
    finally:
        watcher.close()


def test_notify_sets_one_event_for_several_subscriptions(memory_pair) -> None:
    import threading

    sender, receiver = memory_pair
    a, b = receiver.subscribe("demo/a"), receiver.subscribe("demo/b")
    wake = threading.Event()
    a.notify(wake)
    b.notify(wake)
    sender.put("demo/b", b"x")
    assert wake.wait(2.0)
    wake.clear()
    sender.put("demo/a", b"y")
    assert wake.wait(2.0)
    assert [s.payload for s in a.drain()] == [b"y"] and [s.payload for s in b.drain()] == [b"x"]
