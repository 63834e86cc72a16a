"""The secure profile on loopback, for real: a Zenoh router (a Python session in router mode) with
mutual TLS, user/password authentication and the run's access-control list; clients built from
ZenohSettings as a service builds them. Certificates are made here with the openssl CLI.

Denials are observed on the router's own session, which sees every message its links let in: an
actor's forbidden puts go out before an allowed one on the same session, so once the allowed one
has arrived a forbidden one would have too.
"""

from __future__ import annotations

import json
import re
import secrets
import subprocess
from collections.abc import Iterator
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
import zenoh
from conftest import free_ports, wait_until

from modec.errors import ConfigError, TransportError
from modec.settings import ZenohSettings
from modec.sources import load, record
from modec.wire.keys import Keys
from modec.wire.security import SecureProfile, access_control, identity, main
from modec.wire.transport import Subscription, ZenohTransport, zenoh_config
from services.cli import SETTINGS

ROOT = Path(__file__).resolve().parents[2]
RUN, ACTORS = "sec", ["a", "b"]
KEYS = Keys(RUN)
COMPOSE_ACTORS = ["nano-0", "xavier-0", "orin-0"]
IDENTITIES = ["router", "learner", "budget", *(identity("actor", a) for a in ACTORS + COMPOSE_ACTORS)]


# ---------------------------------------------------------------------------- certificates


@dataclass(frozen=True)
class Pki:
    """A CA, a certificate, key and password file per identity, and the router's user dictionary."""

    folder: Path

    @property
    def ca(self) -> Path:
        return self.folder / "certs" / "ca.pem"

    @property
    def users(self) -> Path:
        return self.folder / "zenoh_users.txt"

    def cert(self, who: str) -> Path:
        return self.folder / "certs" / f"{who}.pem"

    def key(self, who: str) -> Path:
        return self.folder / "keys" / f"{who}.key"

    def password_file(self, who: str) -> Path:
        return self.folder / "passwords" / who


def openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def make_pki(folder: Path, identities: list[str]) -> Pki:
    """What docs/security.md tells an operator to run, for ``identities`` (EC P-256, one day)."""
    pki = Pki(folder)
    for sub in ("certs", "keys", "passwords"):
        (folder / sub).mkdir(parents=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    ca_ext = ["-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign"]
    openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", str(pki.ca), "-subj", "/CN=modec-ca", *ca_ext, cwd=folder)
    ext = folder / "leaf.ext"
    ext.write_text("subjectAltName=DNS:localhost,DNS:zenoh-router\nextendedKeyUsage=serverAuth,clientAuth\n")
    for who in identities:
        openssl("req", *ec, "-keyout", str(pki.key(who)), "-out", f"{who}.csr", "-subj", f"/CN={who}", cwd=folder)
        signed = ["-CA", str(pki.ca), "-CAkey", "ca.key", "-CAcreateserial", "-days", "1", "-extfile", str(ext)]
        openssl("x509", "-req", "-in", f"{who}.csr", *signed, "-out", str(pki.cert(who)), cwd=folder)
        pki.password_file(who).write_text(secrets.token_urlsafe(16) + "\n")
    pki.users.write_text("".join(f"{w}:{pki.password_file(w).read_text().strip()}\n" for w in identities))
    return pki


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return make_pki(tmp_path_factory.mktemp("pki"), IDENTITIES)


@pytest.fixture(scope="module")
def foreign_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """Another CA that issued a certificate named ``actor.a``: right name, wrong signer."""
    return make_pki(tmp_path_factory.mktemp("foreign"), [identity("actor", "a")])


# ---------------------------------------------------------------------------- the network


def settings_of(pki: Pki, who: str, endpoint: str) -> ZenohSettings:
    """A client's Zenoh settings in the secure profile, as the environment of a service gives them."""
    return ZenohSettings(
        mode="client",
        connect=[endpoint],
        tls_root_ca=pki.ca,
        tls_cert=pki.cert(who),
        tls_key=pki.key(who),
        user=who,
        password_file=pki.password_file(who),
    )


def opened(settings: ZenohSettings, **overrides: str) -> ZenohTransport:
    """A session as ``modec.runtime.open_transport`` opens it; ``overrides`` (Zenoh paths) first."""
    config = zenoh_config(settings.mode, settings.listen, settings.connect, settings.secure_profile())
    for path, value in overrides.items():
        config.insert_json5(path, value)
    return ZenohTransport(config)


def router_profile(pki: Pki, acl: dict | None) -> SecureProfile:
    return SecureProfile(pki.ca, pki.cert("router"), pki.key("router"), users_file=pki.users, access_control=acl)


@dataclass
class Net:
    endpoint: str
    router: ZenohTransport
    seen: Subscription  # everything the router lets in
    learner: ZenohTransport
    budget: ZenohTransport
    a: ZenohTransport
    b: ZenohTransport


@pytest.fixture(scope="module")
def net(pki: Pki) -> Iterator[Net]:
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    with ZenohTransport(zenoh_config("router", [endpoint], [], router_profile(pki, access_control(RUN, ACTORS)))) as r:
        clients = [opened(settings_of(pki, w, endpoint)) for w in ("learner", "budget", "actor.a", "actor.b")]
        try:
            yield Net(endpoint, r, r.subscribe(f"modec/{RUN}/**"), *clients)
        finally:
            for client in clients:
                client.close()


PROBE = b"probe"


def arrived(sub: Subscription, payload: bytes, timeout: float = 30.0) -> list[tuple[str, bytes]]:
    """Every sample ``sub`` got up to ``payload`` (which must arrive within ``timeout``), but probes."""
    got: list[tuple[str, bytes]] = []
    while (sample := sub.get(timeout=timeout)) is not None:
        if sample.payload == PROBE:  # late copies of what ``published`` sent
            continue
        got.append((sample.key, sample.payload))
        if sample.payload == payload:
            return got
    raise AssertionError(f"{payload!r} did not arrive within {timeout} s; got {got}")


def published(sender: ZenohTransport, receiver: ZenohTransport, key: str, key_expr: str | None = None) -> Subscription:
    """A subscription at ``receiver`` on ``key_expr`` (default ``key``) known to get ``sender``'s
    puts on ``key`` (declarations travel asynchronously: keep putting probes until one arrives)."""
    sub = receiver.subscribe(key_expr or key)
    assert wait_until(lambda: sender.put(key, PROBE) or sub.get(timeout=0.05) is not None, 30.0), key
    sub.drain()
    return sub


def ask_all(client: ZenohTransport, key: str) -> list[bytes]:
    """The replies of every queryable on ``key`` (a service's query asks the best-matching one)."""
    replies = client.session.get(key, target=zenoh.QueryTarget.ALL, timeout=10.0)
    return sorted(r.ok.payload.to_bytes() for r in replies if r.ok is not None)


# ---------------------------------------------------------------------------- who may connect


def test_an_authenticated_client_connects_in_one_attempt(pki: Pki, net: Net) -> None:
    with opened(settings_of(pki, "actor.b", net.endpoint), **{"connect/timeout_ms": "0"}) as client:
        assert list(client.session.info.routers_zid()) == [net.router.session.zid()]


@pytest.mark.parametrize("intruder", ["no credentials", "wrong password", "foreign CA", "no certificate"])
def test_a_client_without_credentials_cannot_connect(pki: Pki, foreign_pki: Pki, net: Net, intruder: str) -> None:
    who = "actor.a"
    password = pki.password_file(who).read_text().strip()
    profile = {  # each lacks one proof; the CA's certificate is public, so every one has it
        "no credentials": SecureProfile(root_ca=pki.ca),
        "wrong password": SecureProfile(pki.ca, pki.cert(who), pki.key(who), user=who, password="guess"),
        "foreign CA": SecureProfile(pki.ca, foreign_pki.cert(who), foreign_pki.key(who), user=who, password=password),
        "no certificate": SecureProfile(root_ca=pki.ca, user=who, password=password),
    }[intruder]
    config = zenoh_config("client", [], [net.endpoint], profile)
    config.insert_json5("connect/timeout_ms", "0")  # one attempt, as the authenticated test makes
    with pytest.raises(TransportError, match="Unable to connect"):
        ZenohTransport(config)


def test_nothing_from_a_refused_peer_gets_through(pki: Pki, net: Net) -> None:
    """A peer session opens without its router; with a wrong password its link is refused at every
    retry and none of its puts reaches the router."""
    wrong = pki.folder / "wrong-password-peer"
    wrong.write_text("guess\n")
    settings = settings_of(pki, "actor.a", net.endpoint).model_copy(update={"mode": "peer", "password_file": wrong})
    key = KEYS.transitions("a")
    with opened(settings) as peer:
        for i in range(20):
            peer.put(key, b"intruder")
            net.a.put(key, f"control {i}".encode())  # the real actor.a, on the same key meanwhile
            assert net.seen.get(timeout=10.0) is not None
        got = [s.payload for s in net.seen.drain()]
        assert b"intruder" not in got
        assert list(peer.session.info.routers_zid()) == [] and list(peer.session.info.peers_zid()) == []


# ---------------------------------------------------------------------------- what each may say


def test_an_actor_publishes_its_own_transitions_and_nothing_else(net: Net) -> None:
    learner_sub = published(net.a, net.learner, KEYS.transitions("a"), KEYS.transitions_all())
    b_weights = net.b.subscribe(KEYS.weights())
    net.seen.drain()
    forbidden = [KEYS.weights(), KEYS.transitions("b"), KEYS.actor_stats("b"), KEYS.credits("b"), KEYS.budget("b")]
    for key in forbidden:
        net.a.put(key, b"forged")
    net.a.put(KEYS.transitions("a"), b"own")  # after the forged ones, on the same session
    assert arrived(net.seen, b"own") == [(KEYS.transitions("a"), b"own")]
    assert arrived(learner_sub, b"own") == [(KEYS.transitions("a"), b"own")]
    assert b_weights.drain() == []
    b_weights.close()
    learner_sub.close()


def test_only_the_learner_publishes_weights(net: Net) -> None:
    a_weights = published(net.learner, net.a, KEYS.weights())
    b_weights = net.b.subscribe(KEYS.weights())
    net.b.put(KEYS.weights(), b"forged by b")
    net.b.put(KEYS.transitions("b"), b"marker")
    arrived(net.seen, b"marker")
    net.learner.put(KEYS.weights(), b"v2")
    assert [p for _, p in arrived(a_weights, b"v2")] == [b"v2"]
    assert wait_until(lambda: any(s.payload == b"v2" for s in b_weights.drain()), 30.0)
    # a late joiner's query is answered by the learner only, though actor.a offers weights too
    learner_answer = net.learner.serve(KEYS.weights(), lambda _k, _p: b"weights from the learner")
    fake_answer = net.a.serve(KEYS.weights(), lambda _k, _p: b"weights from actor.a")
    assert wait_until(lambda: ask_all(net.b, KEYS.weights()) != [], 30.0)
    assert ask_all(net.b, KEYS.weights()) == [b"weights from the learner"]
    for closeable in (learner_answer, fake_answer, a_weights, b_weights):
        closeable.close()


def test_only_the_budget_answers_budget_queries(net: Net) -> None:
    real = net.budget.serve(KEYS.budget_all(), lambda key, _p: f"constraints on {key}".encode())
    fake = net.a.serve(f"modec/{RUN}/budget/**", lambda _k, _p: b"constraints from actor.a")
    assert wait_until(lambda: ask_all(net.b, KEYS.budget("b")) != [], 30.0)
    assert ask_all(net.b, KEYS.budget("b")) == [f"constraints on {KEYS.budget('b')}".encode()]
    assert net.b.request_sync(KEYS.budget("b"), b"", timeout=10.0) == [f"constraints on {KEYS.budget('b')}".encode()]
    assert net.b.request_sync(KEYS.budget("a"), b"", timeout=0.5) == []  # an actor asks on its own key only
    real.close()
    fake.close()


def test_each_announces_its_own_presence_only(net: Net) -> None:
    own = net.a.announce(KEYS.alive("actor", "a"))
    forged = net.a.announce(KEYS.alive("learner", "main"))
    assert wait_until(lambda: KEYS.alive("actor", "a") in net.router.alive(KEYS.alive_all()), 30.0)
    assert net.router.alive(KEYS.alive_all()) == {KEYS.alive("actor", "a")}
    own.close()
    forged.close()


def test_without_the_acl_the_same_forgery_gets_through(pki: Pki) -> None:
    """The control of the tests above: the same router, ACL off, lets actor.a forge weights."""
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    with (
        ZenohTransport(zenoh_config("router", [endpoint], [], router_profile(pki, None))),
        opened(settings_of(pki, "actor.a", endpoint)) as a,
        opened(settings_of(pki, "actor.b", endpoint)) as b,
    ):
        published(a, b, KEYS.weights())  # actor.a forges weights


# ---------------------------------------------------------------------------- settings


def test_the_settings_record_holds_no_secret(pki: Pki, tmp_path: Path) -> None:
    who, prefix = "actor.a", SETTINGS["actor"].model_config["env_prefix"]
    environ = {
        f"{prefix}ACTOR_ID": "a",
        f"{prefix}ZENOH__MODE": "client",
        f"{prefix}ZENOH__CONNECT": '["tls/localhost:7447"]',
        f"{prefix}ZENOH__TLS_ROOT_CA": str(pki.ca),
        f"{prefix}ZENOH__TLS_CERT": str(pki.cert(who)),
        f"{prefix}ZENOH__TLS_KEY": str(pki.key(who)),
        f"{prefix}ZENOH__USER": who,
        f"{prefix}ZENOH__PASSWORD_FILE": str(pki.password_file(who)),
    }
    loaded = load(SETTINGS["actor"], [], environ=environ)
    text = json.dumps(record("actor", loaded))
    password = pki.password_file(who).read_text().strip()
    key_body = pki.key(who).read_text().splitlines()[1]
    assert str(pki.password_file(who)) in text and who in text  # the path and the user, not the secret
    assert password not in text and key_body not in text
    profile = loaded.settings.zenoh.secure_profile()
    assert profile is not None and profile.password == password
    assert password not in repr(profile) and password not in repr(loaded.settings)
    with pytest.raises(ConfigError) as refused:  # Zenoh refuses a password without a user
        zenoh_config("client", [], ["tls/localhost:7447"], SecureProfile(password=password))
    assert password not in str(refused.value) and "**********" in str(refused.value)


def bad(pki: Pki, **values: object) -> str:
    base = settings_of(pki, "learner", "tls/localhost:7447").model_dump(exclude={"user", "password_file"})
    with pytest.raises(ConfigError) as refused:
        ZenohSettings(**{k: v for k, v in {**base, **values}.items() if v != "unset"})
    return str(refused.value)


def test_an_incomplete_secure_profile_stops_the_start(pki: Pki, tmp_path: Path) -> None:
    assert "zenoh.tls_cert = " in bad(pki, tls_cert=tmp_path / "missing.pem") and "no such file" in bad(
        pki, tls_cert=tmp_path / "missing.pem"
    )
    assert re.match(r"zenoh\.tls_key not set", bad(pki, tls_key="unset"))
    assert "zenoh.tls_root_ca" in bad(pki, tls_root_ca="unset")
    assert "tls/localhost:7447 needs" in bad(pki, tls_root_ca="unset", tls_cert="unset", tls_key="unset")
    assert "no endpoint is tls/" in bad(pki, connect=["tcp/localhost:7447"])
    assert "go together" in bad(pki, user="learner")
    assert "router's" in bad(pki, users_file=pki.users)
    with pytest.raises(ConfigError, match=r"zenoh\.tls_cert = .*no such file.*\(from env:MODEC_ACTOR_ZENOH__TLS_CERT"):
        load(SETTINGS["actor"], [], environ={"MODEC_ACTOR_ZENOH__TLS_CERT": str(tmp_path / "missing.pem")})


def test_a_router_process_takes_its_acl_and_users_from_files(pki: Pki, tmp_path: Path, capsys) -> None:
    assert main(["acl", "--run-id", RUN, "--actors", ",".join(ACTORS)]) == 0
    acl_file = tmp_path / "acl.json"
    acl_file.write_text(capsys.readouterr().out)
    listen = [f"tls/localhost:{free_ports(1)[0]}"]
    router_tls = {"tls_root_ca": pki.ca, "tls_cert": pki.cert("router"), "tls_key": pki.key("router")}
    settings = ZenohSettings(mode="router", listen=listen, users_file=pki.users, acl_file=acl_file, **router_tls)
    assert settings.secure_profile() == router_profile(pki, access_control(RUN, ACTORS))
    with opened(settings) as router, opened(settings_of(pki, "actor.a", listen[0])) as a:
        seen = router.subscribe(f"modec/{RUN}/**")
        a.put(KEYS.weights(), b"forged")
        a.put(KEYS.transitions("a"), b"own")
        assert arrived(seen, b"own") == [(KEYS.transitions("a"), b"own")]


def test_modec_router_holds_the_profile_for_its_clients(pki: Pki, tmp_path: Path, capsys) -> None:
    """The `modec router` command as an operator starts it: its certificate, users and ACL files."""
    import sys

    assert main(["acl", "--run-id", RUN, "--actors", ",".join(ACTORS)]) == 0
    acl_file = tmp_path / "acl.json"
    acl_file.write_text(capsys.readouterr().out)
    endpoint = f"tls/localhost:{free_ports(1)[0]}"
    files = ["--tls-root-ca", pki.ca, "--tls-cert", pki.cert("router"), "--tls-key", pki.key("router")]
    files += ["--users-file", pki.users, "--acl-file", acl_file]
    command = [sys.executable, "-m", "services.cli", "router", "--listen", json.dumps([endpoint]), *map(str, files)]
    router = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with (
            opened(settings_of(pki, "learner", endpoint)) as learner,
            opened(settings_of(pki, "actor.a", endpoint)) as a,
            opened(settings_of(pki, "actor.b", endpoint)) as b,
        ):
            transitions = published(a, learner, KEYS.transitions("a"), KEYS.transitions_all())
            weights = published(learner, b, KEYS.weights())
            a.put(KEYS.weights(), b"forged")
            a.put(KEYS.transitions("b"), b"forged")
            a.put(KEYS.transitions("a"), b"own")
            learner.put(KEYS.weights(), b"learner's")
            assert arrived(transitions, b"own") == [(KEYS.transitions("a"), b"own")]
            assert arrived(weights, b"learner's") == [(KEYS.weights(), b"learner's")]
    finally:
        router.terminate()
        output = router.communicate(timeout=30)[0]
    assert router.returncode == 0, output
    assert "listening on tls/" in output and pki.password_file("learner").read_text().strip() not in output


# ---------------------------------------------------------------------------- docker compose


def compose_env(service: dict, override: dict, secrets_folder: Path, endpoint: str) -> dict[str, str]:
    """A service's environment under the override, with its secrets and certs where the test has them."""
    env = {**service["environment"], **override["environment"]}
    resolved = {}
    for var, value in env.items():
        value = re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", str(value)).replace("tls/zenoh-router:7447", endpoint)
        for name in override.get("secrets", []):  # /run/secrets/<name> is the secret's file
            path = re.sub(r"\$\{\w+:-([^}]*)\}", str(secrets_folder), SECURE["secrets"][name]["file"])
            value = value.replace(f"/run/secrets/{name}", path)
        resolved[var] = value.replace("/certs/", f"{secrets_folder}/certs/")
    return resolved


SECURE = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())


def test_compose_runs_in_the_secure_profile(pki: Pki) -> None:
    """docker-compose.secure.yml over docker-compose.yml: the router's file (deploy/secure/router.json5)
    is what zenoh_config builds for it, and every service, with the settings its environment gives,
    connects to that router and may do its job."""
    base = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert set(SECURE["services"]) == set(base["services"])
    router_file = (ROOT / "deploy/secure/router.json5").read_text()
    mounted = SecureProfile(
        Path("/certs/ca.pem"),
        Path("/certs/router.pem"),
        Path("/run/secrets/router_key"),
        users_file=Path("/run/secrets/zenoh_users"),
        access_control=access_control(None, COMPOSE_ACTORS),
    )
    built = zenoh_config("router", ["tls/0.0.0.0:7447"], [], mounted)
    from_file = zenoh.Config.from_json5(router_file)
    for path in ("mode", "listen/endpoints", "scouting", "transport/link/tls", "transport/auth", "access_control"):
        assert json.loads(from_file.get_json(path)) == json.loads(built.get_json(path)), path
    assert json.loads(from_file.get_json("transport/auth/usrpwd/password")) is None

    # the router of that file, on a free loopback port, with the test's certificates as the mounts
    port = free_ports(1)[0]
    local = router_file.replace("/certs/", f"{pki.folder}/certs/").replace("tls/0.0.0.0:7447", f"tls/localhost:{port}")
    local = local.replace("/run/secrets/router_key", str(pki.key("router"))).replace(
        "/run/secrets/zenoh_users", str(pki.users)
    )
    with ZenohTransport(zenoh.Config.from_json5(local)) as router:
        seen = router.subscribe("modec/*/**")
        for name, svc in base["services"].items():
            if "build" not in svc:
                continue
            settings_cls = SETTINGS[svc["command"][1]]
            environ = compose_env(svc, SECURE["services"][name], pki.folder, f"tls/localhost:{port}")
            settings = load(settings_cls, [], environ=environ).settings
            keys = Keys(settings.run_id)
            with opened(settings.zenoh) as client:
                if svc["command"][1] == "actor":  # its own transitions pass, forged weights do not
                    own = keys.transitions(settings.actor_id)
                    client.put(keys.weights(), b"forged")
                    client.put(own, name.encode())
                    assert arrived(seen, name.encode()) == [(own, name.encode())]
                else:  # the learner and the budget service are who they say
                    presence = keys.alive(svc["command"][1], "main")
                    with closing(client.announce(presence)):
                        assert wait_until(lambda key=presence: key in router.alive("modec/*/**"), 30.0)
