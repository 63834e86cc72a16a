"""D2NN (Table A.7): the policy's own settings (``--d2nn.*``) and presets (``--d2nn-preset``)."""

from __future__ import annotations

from typing import ClassVar

from modec.policies.config import PolicyConfig


class D2NNConfig(PolicyConfig):
    """Settings of the ``d2nn`` policy beyond its base network's SAC (``--sac.*``)."""

    POLICY: ClassVar[str] = "d2nn"


D2NNConfig.PRESETS = {"small": D2NNConfig(), "paper": D2NNConfig()}
__all__ = ["D2NNConfig"]
