"""DRNet (Tables A.5, A.6), as a policy builder (not built yet: only its settings exist)."""

from modec.policies.drnet.config import DRNetConfig

__all__ = ["DRNetConfig"]
