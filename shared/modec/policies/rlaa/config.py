"""RL-AA (Tables A.10, A.11): the policy's own settings (``--rlaa.*``) and presets (``--rlaa-preset``)."""

from __future__ import annotations

from typing import ClassVar

from modec.policies.config import PolicyConfig


class RLAAConfig(PolicyConfig):
    """Settings of the ``rlaa`` policy beyond its base network's SAC (``--sac.*``)."""

    POLICY: ClassVar[str] = "rlaa"


RLAAConfig.PRESETS = {"small": RLAAConfig(), "paper": RLAAConfig()}
__all__ = ["RLAAConfig"]
