"""``modec router``: a Zenoh router in Python, for scale-out without the upstream router binary.

Services on other hosts join it as clients (``--zenoh.mode client --zenoh.connect
'["tcp/ROUTER:7447"]'``); multicast and gossip scouting stay off, every endpoint is explicit. It
runs until SIGTERM or SIGINT and logs every connection that opens or closes. Clients reconnect by
themselves when the router restarts on the same endpoint (see :func:`modec.wire.transport.zenoh_config`).
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from modec.errors import TransportError
from modec.runtime import configure_logging, stop_on_signals
from modec.settings import CommandSettings, ZenohSettings
from modec.wire.transport import zenoh_config

log = logging.getLogger("modec.router")


class RouterSettings(CommandSettings):
    """Where the router listens and which other routers it joins."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ROUTER_")

    listen: list[str] = Field(default=["tcp/127.0.0.1:7447"], min_length=1, description="endpoints to listen on")
    connect: list[str] = Field(default=[], description="other routers to connect to (retried forever)")
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(default="INFO", description="stdlib logging level")
    # the secure profile (docs/security.md): the router's certificate, its user dictionary and the ACL
    tls_root_ca: Path | None = Field(default=None, description="PEM certificate of the run's CA (tls/ endpoints)")
    tls_cert: Path | None = Field(default=None, description="PEM certificate of the router, signed by the CA")
    tls_key: Path | None = Field(default=None, description="PEM private key of tls_cert")
    users_file: Path | None = Field(default=None, description="the user:password dictionary file")
    acl_file: Path | None = Field(
        default=None, description="JSON access-control block (python -m modec.wire.security acl)"
    )

    @model_validator(mode="after")
    def _profile(self) -> RouterSettings:
        self.zenoh()  # a half-given secure profile stops the start, naming the setting
        return self

    def zenoh(self) -> ZenohSettings:
        return ZenohSettings(
            mode="router",
            listen=self.listen,
            connect=self.connect,
            tls_root_ca=self.tls_root_ca,
            tls_cert=self.tls_cert,
            tls_key=self.tls_key,
            users_file=self.users_file,
            acl_file=self.acl_file,
        )


def log_link_event(event: zenoh.LinkEvent) -> None:
    """One line per connection opened or closed: who (Zenoh id) and from where."""
    link = event.link
    what = "connected" if event.kind == zenoh.SampleKind.PUT else "disconnected"
    log.info("%s: %s from %s (to %s)", what, link.zid, link.dst, link.src)


def run_router(s: RouterSettings, stop: threading.Event | None = None) -> int:
    """Serve until ``stop`` is set (SIGTERM and SIGINT set it when none is given)."""
    configure_logging(s.log_level)
    if stop is None:
        stop = threading.Event()
        stop_on_signals(stop)
    z = s.zenoh()
    config = zenoh_config("router", z.listen, z.connect, z.secure_profile())
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise TransportError(f"could not open the Zenoh router on {s.listen}: {exc}") from exc
    try:
        # history: links that opened before the listener did (clients retrying to join) are logged too
        listener = session.info.declare_link_events_listener(log_link_event, history=True)
        log.info("router %s listening on %s", session.zid(), ", ".join(s.listen))
        while not stop.wait(0.5):  # timed: a signal must get through to the handler
            pass
        listener.undeclare()
    finally:
        session.close()
    log.info("router stopped")
    return 0
