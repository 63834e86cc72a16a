"""DS-Net (Tables A.8, A.9), as a policy builder (not built yet: only its settings exist)."""

from modec.policies.dsnet.config import DSNetConfig

__all__ = ["DSNetConfig"]
