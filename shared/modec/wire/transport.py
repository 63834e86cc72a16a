"""The transport boundary: Zenoh for real, an in-memory bus for tests and single-process runs.

Every put is reliable with congestion control BLOCK (DROP loses messages under load). Subscriber
callbacks only hand samples to a queue: nothing blocks or calls back into Zenoh there.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import zenoh

from modec.errors import ConfigError, TransportError
from modec.wire.security import SecureProfile

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]


@dataclass(frozen=True)
class Sample:
    key: str
    payload: bytes
    received_at: float = 0.0  # unix time the transport handed it over (for transport latency)


class Closeable(Protocol):
    def close(self) -> None: ...


DEFAULT_QUEUE = 4096  # samples a subscription holds before it drops (a flood must not grow memory)


class Subscription:
    """Samples received on a key expression, in arrival order, at most ``maxsize`` waiting.

    Past ``maxsize`` a new sample is dropped and counted in ``dropped`` (the receiver cannot keep
    up: transitions are resent by their actors, as they are not acknowledged); ``high_water`` is
    the most that ever waited.
    """

    def __init__(self, on_close: Callable[[], None] = lambda: None, maxsize: int = DEFAULT_QUEUE) -> None:
        # queue.Queue, not SimpleQueue: in CPython 3.11 a signal arriving during a timed
        # SimpleQueue.get can turn it into a wait forever (seen on SIGTERM at shutdown).
        self._queue: queue.Queue[Sample] = queue.Queue(maxsize)
        self._on_close = on_close
        self._wake: threading.Event | None = None
        self.dropped = 0
        self.high_water = 0

    def notify(self, event: threading.Event) -> None:
        """Set ``event`` whenever a sample arrives: one wait can watch several subscriptions."""
        self._wake = event

    def push(self, sample: Sample) -> None:
        try:
            self._queue.put_nowait(sample)
        except queue.Full:
            self.dropped += 1
            return
        self.high_water = max(self.high_water, self._queue.qsize())
        if self._wake is not None:
            self._wake.set()

    def get(self, timeout: float | None = None) -> Sample | None:
        """The next sample, waiting up to ``timeout`` seconds (None = forever); None on timeout."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, limit: int = 1 << 30) -> list[Sample]:
        """Every sample waiting now (at most ``limit``), without blocking."""
        out: list[Sample] = []
        while len(out) < limit:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return out

    def close(self) -> None:
        self._on_close()


QueryHandler = Callable[[str, bytes], bytes | None]
"""Answers a query (key, payload) with a reply payload, or None for no reply."""


class Transport(Protocol):
    """What services need from the network."""

    def put(self, key: str, payload: bytes) -> None: ...
    def subscribe(self, key_expr: str, maxsize: int = ...) -> Subscription: ...
    def serve(self, key_expr: str, handler: QueryHandler) -> Closeable: ...
    def request(self, key: str, payload: bytes, on_reply: Callable[[bytes], None], timeout: float) -> None: ...
    def request_sync(self, key: str, payload: bytes, timeout: float) -> list[bytes]: ...
    def announce(self, key: str) -> Closeable: ...
    def alive(self, key_expr: str, timeout: float = 1.0) -> set[str]: ...
    def close(self) -> None: ...


# ---------------------------------------------------------------------------- Zenoh


def zenoh_config(
    mode: Mode = "peer", listen: Sequence[str] = (), connect: Sequence[str] = (), secure: SecureProfile | None = None
) -> zenoh.Config:
    """The one Zenoh config builder: multicast and gossip scouting off, explicit endpoints only.

    Connections retry (peers and clients may start before the process they connect to). Opening a
    client fails after 30 s without its router; peers and routers wait for theirs forever. A lost
    connection is retried forever, at most ``period_max_ms`` apart, by the side that opened it
    (Zenoh's own reconnection; subscribers, queryables and tokens are declared again).
    """
    for endpoint in [*listen, *connect]:
        if "/" not in endpoint:
            raise ConfigError(f"Zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")
    conf: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": list(listen)},
        "connect": {
            "endpoints": list(connect),
            "timeout_ms": 30_000 if mode == "client" else -1,
            "exit_on_failure": mode == "client",
            "retry": {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2},
        },
    }
    if secure is not None:
        _merge(conf, secure_section(secure))
    try:
        return zenoh.Config.from_json5(json.dumps(conf))
    except zenoh.ZError as exc:
        raise ConfigError(f"invalid Zenoh configuration {_masked(conf)}: {exc}") from exc


def secure_section(secure: SecureProfile) -> dict[str, Any]:
    """The secure profile in Zenoh's terms: mutual TLS (``transport.link.tls``), user and password
    authentication (``transport.auth.usrpwd``; the router's user dictionary) and the router's
    access-control list (``access_control``)."""
    section: dict[str, Any] = {}
    if secure.root_ca is not None or secure.cert is not None:
        tls: dict[str, Any] = {"root_ca_certificate": _path(secure.root_ca)}
        if secure.cert is not None:  # the same certificate whichever side opens the link
            tls |= {"listen_certificate": _path(secure.cert), "listen_private_key": _path(secure.key)}
            tls |= {"connect_certificate": _path(secure.cert), "connect_private_key": _path(secure.key)}
        tls["enable_mtls"] = secure.mtls
        section["transport"] = {"link": {"tls": tls}}
    usrpwd = {"user": secure.user, "password": secure.password, "dictionary_file": _path(secure.users_file)}
    if any(value is not None for value in usrpwd.values()):
        section.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}
    if secure.access_control is not None:
        section["access_control"] = secure.access_control
    return section


def _path(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _merge(into: dict[str, Any], more: dict[str, Any]) -> None:
    for key, value in more.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _masked(conf: dict[str, Any]) -> dict[str, Any]:
    """``conf`` fit for a message: the password replaced by stars."""
    usrpwd = conf.get("transport", {}).get("auth", {}).get("usrpwd", {})
    if usrpwd.get("password") is None:
        return conf
    return {**conf, "transport": {**conf["transport"], "auth": {"usrpwd": {**usrpwd, "password": "**********"}}}}


class ZenohTransport:
    """Transport over one Zenoh session (opened here, closed by ``close``)."""

    def __init__(self, config: zenoh.Config) -> None:
        try:
            self.session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise TransportError(f"could not open a Zenoh session: {exc}") from exc
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()
        self._closeables: list[Any] = []

    def put(self, key: str, payload: bytes) -> None:
        with self._lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[key] = publisher
        publisher.put(payload)

    def subscribe(self, key_expr: str, maxsize: int = DEFAULT_QUEUE) -> Subscription:
        subscription = Subscription(maxsize=maxsize)

        def on_sample(sample: zenoh.Sample) -> None:
            subscription.push(Sample(str(sample.key_expr), sample.payload.to_bytes(), time.time()))

        subscriber = self.session.declare_subscriber(key_expr, on_sample)
        subscription._on_close = subscriber.undeclare
        return subscription

    def serve(self, key_expr: str, handler: QueryHandler) -> Closeable:
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            try:
                reply = handler(str(query.key_expr), payload)
            except Exception:  # a handler bug must not kill Zenoh's callback thread
                log.exception("query handler for %s failed", key_expr)
                return
            if reply is not None:
                query.reply(query.key_expr, reply)

        queryable = self.session.declare_queryable(key_expr, on_query)
        return _Undeclare(queryable)

    def request(self, key: str, payload: bytes, on_reply: Callable[[bytes], None], timeout: float) -> None:
        def on_zenoh_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                on_reply(reply.ok.payload.to_bytes())

        self.session.get(key, on_zenoh_reply, payload=payload, timeout=timeout)

    def request_sync(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        replies = self.session.get(key, payload=payload, timeout=timeout)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def announce(self, key: str) -> Closeable:
        return _Undeclare(self.session.liveliness().declare_token(key))

    def alive(self, key_expr: str, timeout: float = 1.0) -> set[str]:
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        return {str(r.ok.key_expr) for r in replies if r.ok is not None}

    def close(self) -> None:
        with self._lock:
            for publisher in self._publishers.values():
                publisher.undeclare()
            self._publishers.clear()
        self.session.close()

    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Undeclare:
    def __init__(self, entity: Any) -> None:
        self._entity = entity

    def close(self) -> None:
        self._entity.undeclare()


# ---------------------------------------------------------------------------- in memory


def key_matches(expr: str, key: str) -> bool:
    """Zenoh key-expression matching for ``*`` (one chunk) and ``**`` (any number of chunks)."""

    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


class MemoryBus:
    """The shared medium of in-memory transports (one per test or single-process run)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subscriptions: list[tuple[str, Subscription]] = []
        self.queryables: list[tuple[str, QueryHandler]] = []
        self.tokens: list[str] = []


class MemoryTransport:
    """Transport over a MemoryBus: synchronous delivery, same semantics as ZenohTransport."""

    def __init__(self, bus: MemoryBus) -> None:
        self.bus = bus

    def put(self, key: str, payload: bytes) -> None:
        with self.bus.lock:
            targets = [s for e, s in self.bus.subscriptions if key_matches(e, key)]
        for subscription in targets:
            subscription.push(Sample(key, bytes(payload), time.time()))

    def subscribe(self, key_expr: str, maxsize: int = DEFAULT_QUEUE) -> Subscription:
        entry: tuple[str, Subscription]

        def remove() -> None:
            with self.bus.lock:
                self.bus.subscriptions.remove(entry)

        entry = (key_expr, Subscription(remove, maxsize))
        with self.bus.lock:
            self.bus.subscriptions.append(entry)
        return entry[1]

    def serve(self, key_expr: str, handler: QueryHandler) -> Closeable:
        entry = (key_expr, handler)
        with self.bus.lock:
            self.bus.queryables.append(entry)
        return _Remove(self.bus, self.bus.queryables, entry)

    def request_sync(self, key: str, payload: bytes, timeout: float) -> list[bytes]:
        with self.bus.lock:
            handlers = [h for e, h in self.bus.queryables if key_matches(e, key)]
        replies = [handler(key, payload) for handler in handlers]
        return [r for r in replies if r is not None]

    def request(self, key: str, payload: bytes, on_reply: Callable[[bytes], None], timeout: float) -> None:
        for reply in self.request_sync(key, payload, timeout):
            on_reply(reply)

    def announce(self, key: str) -> Closeable:
        with self.bus.lock:
            self.bus.tokens.append(key)
        return _Remove(self.bus, self.bus.tokens, key)

    def alive(self, key_expr: str, timeout: float = 1.0) -> set[str]:
        with self.bus.lock:
            return {t for t in self.bus.tokens if key_matches(key_expr, t)}

    def close(self) -> None:
        pass


class _Remove:
    def __init__(self, bus: MemoryBus, items: list[Any], item: Any) -> None:
        self._bus, self._items, self._item = bus, items, item

    def close(self) -> None:
        with self._bus.lock:
            if self._item in self._items:
                self._items.remove(self._item)
