"""docker-compose.yml cannot start here (no Docker engine): check that what it runs is real.

Every modec service in it runs a real ``modec`` command, every MODEC_* variable it sets names an
existing setting (nested ones too), and the settings it builds validate.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from modec.sources import load
from services.cli import COMMANDS, SETTINGS

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
MODEC_SERVICES = {name: svc for name, svc in COMPOSE["services"].items() if "build" in svc}
SUBST = re.compile(r"\$\{(\w+):-([^}]*)\}")


def resolve(value: str) -> str:
    """Compose's ${VAR:-default}, taking the default."""
    return SUBST.sub(lambda m: m.group(2), str(value))


def setting_exists(model: type[BaseModel], path: list[str]) -> bool:
    field = model.model_fields.get(path[0])
    if field is None:
        return False
    if len(path) == 1:
        return True
    nested = field.annotation
    return isinstance(nested, type) and issubclass(nested, BaseModel) and setting_exists(nested, path[1:])


def test_compose_has_router_budget_learner_and_three_actors() -> None:
    services = COMPOSE["services"]
    assert services["zenoh-router"]["image"].startswith("eclipse/zenoh:1.")
    commands = [svc["command"][1] for svc in MODEC_SERVICES.values()]
    assert sorted(commands) == ["actor", "actor", "actor", "budget", "learner"]
    devices = sorted(
        svc["environment"]["MODEC_ACTOR_DEVICE"] for svc in MODEC_SERVICES.values() if svc["command"][1] == "actor"
    )
    assert devices == ["nano", "orin", "xavier"]
    for svc in services.values():
        assert svc.get("restart") in {"unless-stopped", "on-failure", "always"}


@pytest.mark.parametrize("name", sorted(MODEC_SERVICES))
def test_service_runs_a_real_modec_command_with_real_settings(name: str) -> None:
    svc = MODEC_SERVICES[name]
    command = svc["command"]
    assert command[0] == "modec" and command[1] in COMMANDS
    settings_cls = SETTINGS[command[1]]
    prefix = settings_cls.model_config["env_prefix"]
    environ = {}
    for var, value in svc["environment"].items():
        assert var.startswith(prefix), f"{name}: {var} does not start with {prefix}"
        path = var[len(prefix) :].lower().split("__")
        assert setting_exists(settings_cls, path), f"{name}: {var} names no setting of {settings_cls.__name__}"
        environ[var] = resolve(value)
    loaded = load(settings_cls, [], environ=environ)  # validates every value, as `modec <command>` does
    settings = loaded.settings
    assert loaded.sources["zenoh.mode"] == f"env:{prefix}ZENOH__MODE"
    assert loaded.sources["zenoh.listen"] == "default"
    assert settings.zenoh.mode == "client"
    assert settings.zenoh.connect == ["tcp/zenoh-router:7447"]
    assert settings.run_id == "compose"


def test_setting_check_catches_a_wrong_name() -> None:
    assert not setting_exists(SETTINGS["actor"], ["stepz"])
    assert not setting_exists(SETTINGS["actor"], ["zenoh", "modee"])
    assert setting_exists(SETTINGS["actor"], ["zenoh", "mode"])


def test_every_service_draws_the_same_dashboard() -> None:
    # each process sends the run's blueprint: they must all name the same actors, the ones that run
    actor_ids = sorted(
        svc["environment"]["MODEC_ACTOR_ACTOR_ID"]
        for svc in MODEC_SERVICES.values()
        if "MODEC_ACTOR_ACTOR_ID" in svc["environment"]
    )
    for name, svc in MODEC_SERVICES.items():
        prefix = SETTINGS[svc["command"][1]].model_config["env_prefix"]
        settings = load(
            SETTINGS[svc["command"][1]], [], environ={k: resolve(v) for k, v in svc["environment"].items()}
        ).settings
        assert sorted(settings.run_actors) == actor_ids, f"{name} ({prefix}RUN_ACTORS) names other actors"


# ---------------------------------------------------------------------------- without a registry

OFFLINE = yaml.safe_load((ROOT / "docker-compose.offline.yml").read_text())
OFFLINE_SECURE = yaml.safe_load((ROOT / "docker-compose.offline-secure.yml").read_text())


def router_environment(*overrides: dict) -> dict[str, str]:
    environ: dict[str, str] = {}
    for override in overrides:
        environ.update(override["services"]["zenoh-router"].get("environment", {}))
    return {k: resolve(v) for k, v in environ.items()}


def test_the_offline_router_is_modec_router_from_the_project_image() -> None:
    assert set(OFFLINE["services"]) == {"zenoh-router"}, "the offline override changes the router only"
    router = OFFLINE["services"]["zenoh-router"]
    assert resolve(router["image"]) == COMPOSE["services"]["budget"]["image"]  # the image the services run
    assert router["command"] == ["modec", "router"]
    settings = load(SETTINGS["router"], [], environ=router_environment(OFFLINE)).settings
    assert settings.listen == ["tcp/0.0.0.0:7447"]  # where the services' tcp/zenoh-router:7447 reaches it


def test_the_offline_secure_router_holds_the_secure_profile() -> None:
    router = OFFLINE_SECURE["services"]["zenoh-router"]
    assert router["command"] == ["modec", "router"]
    environ = router_environment(OFFLINE, OFFLINE_SECURE)
    prefix = SETTINGS["router"].model_config["env_prefix"]
    for var in environ:
        assert setting_exists(SETTINGS["router"], var[len(prefix) :].lower().split("__")), var
    assert json.loads(environ["MODEC_ROUTER_LISTEN"]) == ["tls/0.0.0.0:7447"]
    # what docker-compose.secure.yml mounts: the certificates and the router's two secrets
    secure = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())["services"]["zenoh-router"]
    assert set(secure["secrets"]) == {"router_key", "zenoh_users"}
    assert environ["MODEC_ROUTER_TLS_KEY"] == "/run/secrets/router_key"
    assert environ["MODEC_ROUTER_USERS_FILE"] == "/run/secrets/zenoh_users"
    assert environ["MODEC_ROUTER_ACL_FILE"] == "/etc/zenoh/acl.json"
    assert "./deploy/secure/acl.json:/etc/zenoh/acl.json:ro" in router["volumes"]


def test_the_offline_acl_is_the_secure_routers_block() -> None:
    from modec.wire.security import access_control

    acl = json.loads((ROOT / "deploy/secure/acl.json").read_text())
    assert acl == access_control(None, ["nano-0", "xavier-0", "orin-0"])
    router = (ROOT / "deploy/secure/router.json5").read_text()
    for rule in acl["rules"]:
        assert json.dumps(rule) in router, rule["id"]  # the same rules as the eclipse/zenoh router's file


def test_the_image_takes_its_base_and_a_wheelhouse() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "ARG BASE=python:3.11-slim" in dockerfile and "FROM ${BASE}" in dockerfile
    assert "--no-index --find-links /wheelhouse" in dockerfile
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv", ".git", "runs", "secrets"} <= set(ignored)
