"""Policies behind one interface, each one builder found by name (docs/design.md, "How a policy is added").

A policy is one folder that registers its builder when imported; the line below that imports it
is all the rest of the code needs. ``get_builder(name)`` finds it; the settings ``--<name>.*`` and
``--<name>-preset`` come from the builder's ``config_class``. Policies from outside the library
register through ``MODEC_POLICY_MODULES`` or the ``modec.policies`` entry points
(:mod:`modec.policies.registry`).
"""

from __future__ import annotations

from modec.policies.base import ActingPolicy, EnvSpec, PolicyBuilder, PolicyLearner, PolicyOutput
from modec.policies.registry import available, builders, get_builder, load_plugins, register

# the built-in policies, in the seed's order (each registers itself): one line per policy
# isort: off
from modec.policies import static  # noqa: E402, F401
from modec.policies import modec  # noqa: E402, F401
from modec.policies import dsnet  # noqa: E402, F401
from modec.policies import d2nn  # noqa: E402, F401
from modec.policies import drnet  # noqa: E402, F401
from modec.policies import rlaa  # noqa: E402, F401
# isort: on

load_plugins()

__all__ = [
    "ActingPolicy",
    "EnvSpec",
    "PolicyBuilder",
    "PolicyLearner",
    "PolicyOutput",
    "available",
    "builders",
    "get_builder",
    "load_plugins",
    "register",
]
