"""DRNet (Tables A.5, A.6): the policy's own settings (``--drnet.*``) and presets (``--drnet-preset``)."""

from __future__ import annotations

from typing import ClassVar

from modec.policies.config import PolicyConfig


class DRNetConfig(PolicyConfig):
    """Settings of the ``drnet`` policy beyond its base network's SAC (``--sac.*``)."""

    POLICY: ClassVar[str] = "drnet"


DRNetConfig.PRESETS = {"small": DRNetConfig(), "paper": DRNetConfig()}
__all__ = ["DRNetConfig"]
