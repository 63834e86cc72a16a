"""Policies behind one interface, each one builder found by name (DESIGN decision 6).

``get_builder(name)`` is the registry: ``static``, ``modec`` and the four baselines (``dsnet``,
``d2nn``, ``drnet``, ``rlaa``), each registering itself by calling :func:`register` when its
module is imported below.
"""

from __future__ import annotations

from modec.errors import ConfigError
from modec.policies.base import ActingPolicy, EnvSpec, PolicyBuilder, PolicyLearner, PolicyOutput, Schedule

PLANNED: tuple[str, ...] = ()  # names reserved for policies not built yet
_BUILDERS: dict[str, PolicyBuilder] = {}


def register(builder: PolicyBuilder) -> PolicyBuilder:
    """Make ``builder`` available under ``builder.name``."""
    if builder.name in _BUILDERS:
        raise ValueError(f"policy {builder.name!r} is registered twice")
    _BUILDERS[builder.name] = builder
    return builder


def available() -> tuple[str, ...]:
    """Names of the policies that can be run, in registration order."""
    return tuple(_BUILDERS)


def get_builder(name: str) -> PolicyBuilder:
    """The builder of policy ``name``; ConfigError naming the choices otherwise."""
    try:
        return _BUILDERS[name]
    except KeyError:
        state = "is not built yet" if name in PLANNED else "is unknown"
        raise ConfigError(f"policy {name!r} {state}; available: {', '.join(available())}") from None


from modec.policies import static  # noqa: E402, I001  (registers itself, first)
from modec.policies import modec  # noqa: E402  (registers itself)
from modec.policies import dsnet  # noqa: E402  (the baselines, in the seed's order)
from modec.policies import d2nn  # noqa: E402
from modec.policies import drnet  # noqa: E402
from modec.policies import rlaa  # noqa: E402

__all__ = [
    "PLANNED",
    "ActingPolicy",
    "EnvSpec",
    "PolicyBuilder",
    "PolicyLearner",
    "PolicyOutput",
    "Schedule",
    "available",
    "d2nn",
    "drnet",
    "dsnet",
    "get_builder",
    "modec",
    "register",
    "rlaa",
    "static",
]
