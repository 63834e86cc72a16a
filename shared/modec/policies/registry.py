"""The policy registry: every policy is one builder, found by its name.

The built-in policies register themselves when :mod:`modec.policies` imports their folders (one
line each, in ``modec/policies/__init__.py``). A policy from elsewhere registers the same way,
from a module that every process of a run imports: the modules named in the environment variable
``MODEC_POLICY_MODULES`` (comma-separated; ``modec up`` passes its environment to its children),
and those of the ``modec.policies`` entry-point group of installed packages.
"""

from __future__ import annotations

import importlib
import logging
import os
from importlib.metadata import entry_points
from typing import Any, TypeVar

from modec.errors import ConfigError
from modec.policies.base import PolicyBuilder

log = logging.getLogger(__name__)

POLICY_MODULES_ENV = "MODEC_POLICY_MODULES"
ENTRY_POINT_GROUP = "modec.policies"
_BUILDERS: dict[str, PolicyBuilder[Any]] = {}
B = TypeVar("B", bound=PolicyBuilder[Any])


def register(builder: B) -> B:
    """Make ``builder`` available under ``builder.name``."""
    if not builder.name or not builder.name.isidentifier() or builder.name != builder.name.lower():
        raise ValueError(f"policy name {builder.name!r}: a lower-case identifier is needed (it names --<name>.*)")
    if builder.name in _BUILDERS:
        raise ValueError(f"policy {builder.name!r} is registered twice")
    _BUILDERS[builder.name] = builder
    return builder


def available() -> tuple[str, ...]:
    """Names of the policies that can be run, in registration order."""
    return tuple(_BUILDERS)


def builders() -> tuple[PolicyBuilder[Any], ...]:
    """Every registered builder, in registration order."""
    return tuple(_BUILDERS.values())


def get_builder(name: str) -> PolicyBuilder[Any]:
    """The builder of policy ``name``; ConfigError naming the choices otherwise."""
    try:
        return _BUILDERS[name]
    except KeyError:
        raise ConfigError(f"policy {name!r} is unknown; available: {', '.join(available())}") from None


def load_plugins(environ: os._Environ[str] | dict[str, str] | None = None) -> list[str]:
    """Import the policy modules named by ``MODEC_POLICY_MODULES`` and the ``modec.policies``
    entry points (each registers its builder); the modules imported. A module that cannot be
    imported stops the start with a message that names it."""
    environ = os.environ if environ is None else environ
    names = [n.strip() for n in environ.get(POLICY_MODULES_ENV, "").split(",") if n.strip()]
    names += [ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)]
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(
                f"{POLICY_MODULES_ENV} / entry point names the policy module {name!r}, which cannot be imported: {exc}"
            ) from exc
        log.debug("policy module %s imported", name)
    return names


__all__ = ["POLICY_MODULES_ENV", "available", "builders", "get_builder", "load_plugins", "register"]
