"""DS-Net (Tables A.8, A.9): the policy's own settings (``--dsnet.*``) and presets (``--dsnet-preset``)."""

from __future__ import annotations

from typing import ClassVar

from modec.policies.config import PolicyConfig


class DSNetConfig(PolicyConfig):
    """Settings of the ``dsnet`` policy beyond its base network's SAC (``--sac.*``)."""

    POLICY: ClassVar[str] = "dsnet"


DSNetConfig.PRESETS = {"small": DSNetConfig(), "paper": DSNetConfig()}
__all__ = ["DSNetConfig"]
