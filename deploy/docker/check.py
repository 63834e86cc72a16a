"""The compose check: ``docker compose up`` for real, on this machine (``.ci/run`` runs it after the
README's test command).

    python deploy/docker/check.py [--steps 1500] [--keep]

1. The engine: ``dockerd`` is installed (Debian's docker.io, docker-compose, debootstrap) and
   started where it is missing, as root; otherwise it stops, saying what is missing.
2. The images: ``deploy/docker/prepare`` (the base from Debian packages, the wheelhouse, modec:latest;
   what is built already is kept). Every command of ``modec --help`` answers ``--help`` inside the
   image, and ``modec fuzz --cases 50`` runs there with no network.
3. The fleet: ``docker-compose.yml`` with ``docker-compose.offline.yml`` (the router is ``modec
   router`` from the image), ``MODEC_STEPS`` per actor. A third of the way in, the learner's process
   is killed (SIGKILL from the host, as a crash; the engine takes ``docker kill`` for a manual stop
   and restarts nothing): its restart policy brings it back and it resumes from its log. When the three actors
   have exited 0, the learner and the budget are stopped, ``modec summarize`` merges the run folder,
   and it asserts: every actor's transitions arrived, 0 lost, 0 duplicates stored, the learner
   restarted and resumed, the Rerun files and ``summary.json`` are in the mounted run folder.
4. The secure profile (``docker-compose.secure.yml`` and ``docker-compose.offline-secure.yml``),
   with certificates made here: the fleet runs as in 3 (shorter), and a container on the same
   network without credentials cannot open a session to the router (plain TCP, and TLS with the
   public CA but no certificate, user or password).

Traffic stays on this machine: the compose network between the containers started here, and the
router's port published on loopback only. Each step prints its wall time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
IMAGE = os.environ.get("MODEC_IMAGE", "modec:latest")
ACTORS = {"actor-nano": "nano-0", "actor-xavier": "xavier-0", "actor-orin": "orin-0"}
PLAIN = ["docker-compose.yml", "docker-compose.offline.yml"]
SECURE = [*PLAIN[:1], "docker-compose.secure.yml", PLAIN[1], "docker-compose.offline-secure.yml"]
IDENTITIES = ["router", "learner", "budget", *(f"actor.{a}" for a in ACTORS.values())]
STARTED = time.monotonic()


class CheckFailed(SystemExit):
    def __init__(self, message: str) -> None:
        super().__init__(f"compose check FAILED: {message}")


def say(message: str) -> None:
    print(f"[compose-check {time.monotonic() - STARTED:6.0f}s] {message}", flush=True)


def run(argv: Sequence[str], check: bool = True, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(list(argv), text=True, capture_output=True, **kwargs)
    if check and done.returncode != 0:
        raise CheckFailed(f"{' '.join(argv)} exited {done.returncode}:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return done


def wait_for(what: str, condition: Callable[[], bool], timeout_s: float, every_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise CheckFailed(f"{what}: not within {timeout_s:.0f} s")
        time.sleep(every_s)


# ---------------------------------------------------------------------------- 1. the engine


def engine_answers() -> bool:
    return shutil.which("docker") is not None and run(["docker", "info"], check=False).returncode == 0


def ensure_engine() -> None:
    if engine_answers():
        say("Docker engine: running")
        return
    root = os.geteuid() == 0
    missing = [tool for tool in ("dockerd", "docker-compose", "debootstrap") if shutil.which(tool) is None]
    if missing:
        if not root:
            raise CheckFailed(
                f"{', '.join(missing)} missing and this is not root: install them "
                "(apt-get install -y docker.io docker-compose debootstrap) and start dockerd, or run as root"
            )
        say(f"installing {', '.join(missing)} (apt-get)")
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        if run(
            ["apt-get", "install", "-y", "-q", "docker.io", "docker-compose", "debootstrap"], False, env=env
        ).returncode:
            run(["apt-get", "update", "-q"], env=env)
            run(["apt-get", "install", "-y", "-q", "docker.io", "docker-compose", "debootstrap"], env=env)
    if not root:
        raise CheckFailed("the Docker engine is installed but not running, and this is not root: start dockerd")
    log_path = os.environ.get("MODEC_DOCKERD_LOG", "/tmp/modec-dockerd.log")
    with open(log_path, "a") as log:  # dockerd keeps its own copy
        subprocess.Popen(["dockerd"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    wait_for(f"dockerd answering (see {log_path})", engine_answers, 90, 1.0)
    say("Docker engine: started (dockerd)")


def compose_command() -> list[str]:
    if run(["docker", "compose", "version"], check=False).returncode == 0:
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    raise CheckFailed("neither `docker compose` (v2) nor `docker-compose` is installed")


# ---------------------------------------------------------------------------- 2. the images


def build_images() -> None:
    started = time.monotonic()
    prepare = subprocess.run([str(ROOT / "deploy/docker/prepare")], text=True)
    if prepare.returncode:
        raise CheckFailed(f"deploy/docker/prepare exited {prepare.returncode}")
    size = int(run(["docker", "image", "inspect", "-f", "{{.Size}}", IMAGE]).stdout)
    say(f"images ready in {time.monotonic() - started:.0f} s; {IMAGE} is {size / 1e9:.2f} GB")


COMMANDS_IN_IMAGE = """
import contextlib, io, sys
from services.cli import COMMANDS, main
failed = []
for name in sorted(COMMANDS):
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            code = main([*name.split(), "--help"])
        except SystemExit as exc:
            code = exc.code
    if code not in (0, None):
        failed.append(f"{name}: exit {code}")
print(f"{len(COMMANDS) - len(failed)} of {len(COMMANDS)} commands answer --help")
sys.exit("\\n".join(failed) or None)
"""


def commands_in_image() -> None:
    started = time.monotonic()
    helped = run(["docker", "run", "--rm", "--network", "none", IMAGE, "python", "-c", COMMANDS_IN_IMAGE])
    fuzz = run(["docker", "run", "--rm", "--network", "none", IMAGE, "modec", "fuzz", "--cases", "50"])
    last = (fuzz.stdout.strip().splitlines() or ["(no output)"])[-1]
    say(
        f"inside the image: {helped.stdout.strip()}; modec fuzz --cases 50: {last} ({time.monotonic() - started:.0f} s)"
    )


# ---------------------------------------------------------------------------- 3. and 4. the fleet


class Fleet:
    """One compose project: its files, its environment, its containers."""

    def __init__(self, compose: list[str], project: str, files: list[str], env: dict[str, str]) -> None:
        self.project, self.run_id = project, env["MODEC_RUN_ID"]
        self.base = [*compose, "-p", project, *(a for f in files for a in ("-f", str(ROOT / f)))]
        self.env = {**os.environ, "MODEC_ROUTER_PUBLISH": "127.0.0.1::7447", **env}
        self.folder = ROOT / "runs" / self.run_id

    def compose(self, *args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
        return run([*self.base, *args], check=check, env=self.env, cwd=ROOT)

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-q", service).stdout.split()
        if not ids:
            raise CheckFailed(f"{self.project}: no container for {service}")
        return ids[0]

    def state(self, service: str) -> dict[str, Any]:
        out = run(["docker", "inspect", "-f", "{{json .State}}|{{.RestartCount}}", self.container(service)]).stdout
        state, restarts = out.strip().rsplit("|", 1)
        return {**json.loads(state), "RestartCount": int(restarts)}

    def steps_done(self) -> int:
        total = 0
        for part in (self.folder / "parts").glob("actor-*.json"):
            with contextlib.suppress(ValueError, OSError):  # being written: next time
                total += int(json.loads(part.read_text()).get("env_steps", 0))
        return total

    def actors_exited(self) -> bool:
        states = {s: self.state(s) for s in ACTORS}
        failed = {s: st["ExitCode"] for s, st in states.items() if st["Status"] == "exited" and st["ExitCode"] != 0}
        if failed:
            raise CheckFailed(f"actors exited with an error: {failed}; see `{' '.join(self.base)} logs`")
        return all(st["Status"] == "exited" for st in states.values())

    def up(self) -> None:
        started = time.monotonic()
        if self.folder.exists():
            shutil.rmtree(self.folder)
        self.compose("up", "-d", "--no-build")
        containers = len(self.compose("ps", "-q").stdout.split())
        say(f"{self.project}: up ({containers} containers) in {time.monotonic() - started:.0f} s")

    def finish(self, timeout_s: float) -> dict[str, Any]:
        started = time.monotonic()
        wait_for(f"{self.project}: the actors finishing", self.actors_exited, timeout_s)
        say(f"{self.project}: the three actors exited 0 ({time.monotonic() - started:.0f} s after the wait began)")
        self.compose("stop", "-t", "60", "learner", "budget")  # SIGTERM: the learner writes its checkpoint and part
        summarize = run([sys.executable, "-m", "services.cli", "summarize", "--out", str(self.folder)], cwd=ROOT)
        print(summarize.stdout, flush=True)
        return json.loads((self.folder / "summary.json").read_text())

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "40", check=False).stdout

    def down(self) -> None:
        self.compose("down", "-v", "--remove-orphans", "-t", "10", check=False)

    @contextlib.contextmanager
    def running(self, keep: bool) -> Iterator[None]:
        """Up (from a clean slate); on a failure its last log lines; down afterwards unless ``keep``."""
        self.down()
        try:
            self.up()
            yield
        except CheckFailed:
            print(self.logs(), file=sys.stderr)
            raise
        finally:
            if not keep:
                self.down()


def assert_delivered(summary: dict[str, Any], steps: int, project: str) -> dict[str, int]:
    """Every actor's transitions arrived, none lost, none stored twice; the per-actor counts."""
    learner = summary.get("learner") or {}
    held = {a: int(n) for a, n in learner.get("transitions_received_by_actor", {}).items()}
    problems = []
    if summary.get("transitions_lost") != 0:
        problems.append(f"transitions lost: {summary.get('transitions_lost')}")
    if summary.get("duplicates") not in (0, None):
        problems.append(f"duplicates stored: {summary.get('duplicates')}")
    if summary.get("duplicates") is None:
        problems.append("the learner's log audit is missing (duplicates unknown)")
    for actor in ACTORS.values():
        if held.get(actor, 0) != steps:
            problems.append(f"{actor}: the learner holds {held.get(actor, 0)} of its {steps} transitions")
    if problems:
        raise CheckFailed(f"{project}: " + "; ".join(problems))
    return held


def assert_files(folder: Path) -> list[str]:
    rrd = sorted(p.name for p in (folder / "rerun").glob("*.rrd")) if (folder / "rerun").is_dir() else []
    missing = [name for name in ("summary.json", "summary.md") if not (folder / name).is_file()]
    if missing or not rrd:
        raise CheckFailed(f"{folder}: missing {missing + ([] if rrd else ['rerun/*.rrd'])}")
    return rrd


def plain_fleet(compose: list[str], steps: int, keep: bool) -> None:
    fleet = Fleet(
        compose, "modec-check", PLAIN, {"MODEC_RUN_ID": f"compose-check-{os.getpid()}", "MODEC_STEPS": str(steps)}
    )
    with fleet.running(keep):
        wait_for("a third of the steps", lambda: fleet.steps_done() >= steps, 600)  # 3 actors: steps = a third
        before = fleet.state("learner")
        # SIGKILL of the learner's process from the host, as a crash or the OOM killer: Docker's engine
        # takes `docker kill` for a manual stop and does not restart it, whatever the policy
        pid = run(["docker", "inspect", "-f", "{{.State.Pid}}", fleet.container("learner")]).stdout.strip()
        os.kill(int(pid), signal.SIGKILL)
        killed_at = time.monotonic()
        say(f"SIGKILL of the learner (pid {pid}) at {fleet.steps_done()} of {3 * steps} actor steps")

        def back() -> bool:
            state = fleet.state("learner")
            return state["Running"] and state["RestartCount"] > before["RestartCount"]

        wait_for("the learner back after its kill (restart policy)", back, 120, 0.5)
        say(f"learner back by its restart policy {time.monotonic() - killed_at:.1f} s after the kill")
        summary = fleet.finish(timeout_s=900)
        held = assert_delivered(summary, steps, fleet.project)
        learner = summary.get("learner", {})
        resumed = learner.get("resumed_from_updates")
        if resumed is None:
            raise CheckFailed(f"the restarted learner did not resume (learner: {json.dumps(learner)[:400]})")
        rrd = assert_files(fleet.folder)
        say(
            f"plain fleet: held {held}, 0 lost, 0 duplicates stored, resends dropped "
            f"{summary.get('duplicates_dropped')}; learner resumed at update {resumed} with "
            f"{learner.get('replay_log', {}).get('recovered_batches')} batches read back from its log; "
            f"{len(rrd)} Rerun files in {fleet.folder}"
        )


def make_secrets(folder: Path) -> None:
    for sub in ("certs", "keys", "passwords"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    ca_key, ca = folder / "ca.key", folder / "certs/ca.pem"
    run(["openssl", "req", "-x509", *ec, "-days", "2", "-keyout", str(ca_key), "-out", str(ca), "-subj", "/CN=modec-ca",
         "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign"])  # fmt: skip
    ext = folder / "leaf.ext"
    ext.write_text("subjectAltName=DNS:zenoh-router,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\n")
    users = []
    for who in IDENTITIES:
        csr = folder / f"{who}.csr"
        run(
            ["openssl", "req", *ec, "-keyout", str(folder / f"keys/{who}.key"), "-out", str(csr), "-subj", f"/CN={who}"]
        )
        run(["openssl", "x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key), "-CAcreateserial",
             "-days", "2", "-extfile", str(ext), "-out", str(folder / f"certs/{who}.pem")])  # fmt: skip
        if who != "router":
            password = run(["openssl", "rand", "-hex", "16"]).stdout.strip()
            (folder / f"passwords/{who}").write_text(password + "\n")
            users.append(f"{who}:{password}")
    (folder / "zenoh_users.txt").write_text("\n".join(users) + "\n")
    # the containers run as root; the files stay readable by their owner only
    for path in [*folder.glob("keys/*"), *folder.glob("passwords/*"), folder / "zenoh_users.txt"]:
        path.chmod(0o600)


INTRUDER = """
import sys
from pathlib import Path
from modec.errors import TransportError
from modec.wire.security import SecureProfile
from modec.wire.transport import ZenohTransport, zenoh_config
attempts = {
    "plain tcp, no credentials": ("tcp/zenoh-router:7447", None),
    "tls with the public CA, no certificate, user or password": (
        "tls/zenoh-router:7447", SecureProfile(root_ca=Path("/certs/ca.pem"))
    ),
}
through = []
for name, (endpoint, profile) in attempts.items():
    config = zenoh_config("client", [], [endpoint], profile)
    config.insert_json5("connect/timeout_ms", "3000")
    try:
        ZenohTransport(config).close()
        through.append(name)
    except TransportError as error:
        print(f"refused ({name}): {str(error).splitlines()[0][:120]}")
sys.exit(f"connected without credentials: {through}" if through else None)
"""


def secure_fleet(compose: list[str], steps: int, keep: bool) -> None:
    secrets = ROOT / "runs" / f"compose-check-secrets-{os.getpid()}"
    make_secrets(secrets)
    env = {
        "MODEC_RUN_ID": f"compose-check-secure-{os.getpid()}",
        "MODEC_STEPS": str(steps),
        "MODEC_SECRETS": str(secrets),
    }
    fleet = Fleet(compose, "modec-check-secure", SECURE, env)
    try:
        with fleet.running(keep):
            network = f"{fleet.project.replace('-', '')}_default"
            names = run(["docker", "network", "ls", "--format", "{{.Name}}"]).stdout.split()
            network = next((n for n in names if n.startswith(fleet.project) or n == network), network)
            mounts = ["-v", f"{secrets / 'certs'}:/certs:ro"]
            intruder = run(
                ["docker", "run", "--rm", "--network", network, *mounts, IMAGE, "python", "-c", INTRUDER], check=False
            )
            print(intruder.stdout.strip(), flush=True)
            if intruder.returncode != 0:
                raise CheckFailed(f"the secure profile let a container in: {intruder.stderr.strip()[-600:]}")
            summary = fleet.finish(timeout_s=900)
            held = assert_delivered(summary, steps, fleet.project)
            assert_files(fleet.folder)
            say(f"secure fleet: held {held}, 0 lost; a container without credentials was refused twice")
    finally:
        if not keep:
            shutil.rmtree(secrets, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=int(os.environ.get("MODEC_STEPS", 1500)), help="per actor")
    parser.add_argument("--secure-steps", type=int, default=400, help="per actor, in the secure profile")
    parser.add_argument("--keep", action="store_true", help="leave the containers and run folders for a look")
    args = parser.parse_args(argv)
    ensure_engine()
    compose = compose_command()
    build_images()
    commands_in_image()
    plain_fleet(compose, args.steps, args.keep)
    secure_fleet(compose, args.secure_steps, args.keep)
    say(f"compose check passed in {time.monotonic() - STARTED:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
