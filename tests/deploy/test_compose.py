"""docker-compose.yml cannot start here (no Docker engine): check that what it runs is real.

Every modec service in it runs a real ``modec`` command, every MODEC_* variable it sets names an
existing setting (nested ones too), and the settings it builds validate.
"""

from __future__ import annotations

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
