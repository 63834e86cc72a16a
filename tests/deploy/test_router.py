"""``modec router`` with clients in other processes: they outlive the router's restart and cut links.

First on loopback (the router killed with SIGKILL and started again on the same port, as compose's
``restart: unless-stopped`` does), then across emulated hosts: network namespaces joined by veth
pairs (netns.py), the router in one, a publisher and a subscriber client in two others, with a
delaying and cutting TCP relay on each client's link and tc's tbf rate limiter on one veth.
Neither client is ever restarted: Zenoh's own reconnection (modec.wire.transport.zenoh_config) does it.
"""

from __future__ import annotations

import json
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest
from conftest import free_ports
from netns import MODEC, PROGRAM, Host, NetnsUnavailable, Network, Program, sub_stats

KEY = "modec/test-router/stream"


def router_argv(*listen: str) -> list[str]:
    return [*MODEC, "router", "--listen", json.dumps(list(listen))]


def wait_listening(router: Program) -> None:
    router.wait_for(lambda lines: any("listening on" in line for line in lines), 60, "the router to listen")


def wait_flowing(sub: Program, after: float, timeout: float) -> dict:
    """The first stats line of ``sub`` later than unix time ``after`` that counted messages."""

    def arrived(_lines: list[str]) -> bool:
        return any(s["t"] > after and s["got"] > 0 for s in sub_stats(sub))

    sub.wait_for(arrived, timeout, "messages to arrive")
    return next(s for s in sub_stats(sub) if s["t"] > after and s["got"] > 0)


def quiet_between(sub: Program, start: float, end: float) -> bool:
    """No message arrived in [start, end] and the subscriber reported throughout."""
    window = [s for s in sub_stats(sub) if start <= s["t"] <= end]
    return len(window) >= 3 and all(s["got"] == 0 for s in window)


# ---------------------------------------------------------------------------- loopback


def test_clients_reconnect_by_themselves_when_the_router_restarts() -> None:
    endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
    net = Network()  # here only the keeper of the processes: everything runs on loopback
    try:
        router = net.run(None, router_argv(endpoint))
        wait_listening(router)
        sub = net.run(None, [*PROGRAM, "sub", endpoint, KEY])
        pub = net.run(None, [*PROGRAM, "pub", endpoint, KEY, "50", "64"])
        wait_flowing(sub, 0.0, 30)
        router.wait_for(lambda lines: router.contains("connected:") >= 2, 30, "both clients in the router's log")

        router.kill()
        killed = time.time()
        sub.wait_for(lambda _: quiet_between(sub, killed + 0.3, time.time()), 10, "the flow to stop")
        last_before = max(s["seq"] for s in sub_stats(sub))

        restarted = net.run(None, router_argv(endpoint))
        wait_listening(restarted)
        # the messages flow again once the router listens (the clients retry at least every second;
        # the bound is generous for a slow machine, whose router takes seconds to start too), and
        # neither client restarted
        resumed = wait_flowing(sub, time.time() - 0.2, 30)
        assert pub.alive() and sub.alive()
        # what was put while no router ran is lost, not queued: the sequence jumps
        assert resumed["seq"] > last_before + 25
        restarted.wait_for(lambda _: restarted.contains("connected:") >= 2, 30, "both clients reconnecting")
        assert restarted.stop() == 0 and restarted.contains("router stopped") == 1
    finally:
        net.close()


# ---------------------------------------------------------------------------- across namespaces


@dataclass
class Hosts:
    net: Network
    router: Program
    router_host: Host
    pub_host: Host
    sub_host: Host
    router_for_pub: str  # the router's address on the publisher's link
    router_for_sub: str
    pub_dev: str  # the publisher's end of its link


@pytest.fixture(scope="module")
def hosts() -> Iterator[Hosts]:
    net = Network()
    try:
        try:
            router_host = net.host("router")
        except NetnsUnavailable as exc:
            pytest.skip(str(exc))
        pub_host, sub_host = net.host("pub"), net.host("sub")
        _, router_for_pub, pub_dev = net.link(pub_host, router_host)
        _, router_for_sub, _ = net.link(sub_host, router_host)
        router = net.run(router_host, router_argv(f"tcp/{router_for_pub}:7447", f"tcp/{router_for_sub}:7447"))
        wait_listening(router)
        yield Hosts(net, router, router_host, pub_host, sub_host, router_for_pub, router_for_sub, pub_dev)
    finally:
        net.close()


def test_across_hosts_messages_flow_delayed_and_resume_after_a_cut(hosts: Hosts) -> None:
    h = hosts
    programs: list[Program] = []
    try:
        # each client reaches the router through a relay on its own host's loopback: 60 + 40 ms
        for host, router_address, delay_ms in ((h.pub_host, h.router_for_pub, 60), (h.sub_host, h.router_for_sub, 40)):
            relay = Program(host.argv([*PROGRAM, "relay", "127.0.0.1:7447", f"{router_address}:7447", str(delay_ms)]))
            programs.append(relay)
            relay.wait_for(lambda lines: any(line.startswith("ready") for line in lines), 30, "the relay")
        relays = programs[:2]
        disconnects_before = h.router.contains("disconnected:")
        sub = Program(h.sub_host.argv([*PROGRAM, "sub", "tcp/127.0.0.1:7447", KEY]))
        pub = Program(h.pub_host.argv([*PROGRAM, "pub", "tcp/127.0.0.1:7447", KEY, "50", "64"]))
        programs += [sub, pub]
        first = wait_flowing(sub, 0.0, 30)

        # delayed: every message took both relays' delay, and not much more
        sub.wait_for(lambda _: sub_stats(sub)[-1]["t"] > first["t"] + 1.0, 30, "a second of messages")
        latencies = [s["lat_ms"] for s in sub_stats(sub) if s["t"] >= first["t"] and s["lat_ms"] is not None]
        assert 100 <= statistics.median(latencies) < 100 + 150, latencies

        # both links cut, and refused for 2 s
        for relay in relays:
            relay.send("cut 2")
        cut = time.time()
        for relay in relays:
            relay.wait_for(lambda lines: any(line.startswith("cut ") and line != "cut 0" for line in lines), 5, "a cut")
        for relay in relays:
            relay.wait_for(lambda lines: "open" in lines, 10, "the link to come back")
        opened = time.time()
        wait_flowing(sub, opened, 30)  # flowing again once the links are back (generous for a slow machine)
        assert quiet_between(sub, cut + 0.3, opened - 0.1), "messages arrived while the links were cut"
        assert pub.alive() and sub.alive()
        # the router saw both clients go and come back
        assert h.router.contains("disconnected:") >= disconnects_before + 2
    finally:
        for program in reversed(programs):
            program.stop(timeout=5)


def test_across_hosts_throughput_is_bounded_by_the_link_rate(hosts: Hosts) -> None:
    h = hosts
    rate_bytes_s = 4e6 / 8  # tbf at 4 mbit/s on the publisher's link
    programs: list[Program] = []
    h.net.rate_limit(h.pub_host, h.pub_dev, "4mbit")
    try:
        sub = Program(h.sub_host.argv([*PROGRAM, "sub", f"tcp/{h.router_for_sub}:7447", KEY]))
        pub = Program(h.pub_host.argv([*PROGRAM, "pub", f"tcp/{h.router_for_pub}:7447", KEY, "0", "8192"]))
        programs += [sub, pub]
        first = wait_flowing(sub, 0.0, 30)

        def measured(after: float, seconds: float) -> float:
            sub.wait_for(lambda _: sub_stats(sub)[-1]["t"] > after + seconds, seconds + 10, "the measurement")
            window = [s for s in sub_stats(sub) if after <= s["t"] <= after + seconds]
            return (window[-1]["bytes"] - window[0]["bytes"]) / (window[-1]["t"] - window[0]["t"])

        # flat out, after the bucket's first burst; over seconds, as the subscriber reads in bursts
        limited = measured(first["t"] + 1.0, 3.0)
        assert 0.4 * rate_bytes_s < limited < 1.25 * rate_bytes_s, limited
        h.net.unlimit(h.pub_host, h.pub_dev)
        # the limit was the bound, not the programs: once the backlog has drained (it may take a few
        # windows on a busy machine), a second gets well past the rate
        unlimited: list[float] = []
        while len(unlimited) < 5 and not (unlimited and unlimited[-1] > 3 * rate_bytes_s):
            unlimited.append(measured(time.time() + 0.3, 1.0))
        assert max(unlimited) > 3 * rate_bytes_s, (limited, unlimited)
    finally:
        for program in reversed(programs):
            program.stop(timeout=5)
        h.net.unlimit(h.pub_host, h.pub_dev)
