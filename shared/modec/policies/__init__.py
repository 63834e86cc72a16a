"""Policies behind one interface; ``make_policy`` builds one by name."""

from __future__ import annotations

from modec.devices import DeviceProfile
from modec.errors import ConfigError
from modec.policies.base import Policy, PolicyOutput
from modec.policies.networks import ModularNetConfig

AVAILABLE = ("static",)
PLANNED = ("modec", "dsnet", "d2nn", "drnet", "rlaa")


def make_policy(
    name: str,
    obs_dim: int,
    action_dim: int,
    device: DeviceProfile,
    net: ModularNetConfig | None = None,
) -> Policy:
    """Build the policy called ``name`` for ``device``."""
    if name == "static":
        from modec.policies.static import StaticPolicy

        return StaticPolicy(obs_dim, action_dim, device, net)
    if name in PLANNED:
        raise ConfigError(f"policy {name!r} is not built yet; available: {', '.join(AVAILABLE)}")
    raise ConfigError(f"unknown policy {name!r}; available: {', '.join(AVAILABLE)}")


__all__ = ["AVAILABLE", "Policy", "PolicyOutput", "make_policy"]
