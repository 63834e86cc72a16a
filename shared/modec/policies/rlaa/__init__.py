"""RL-AA (Tables A.10, A.11), as a policy builder (not built yet: only its settings exist)."""

from modec.policies.rlaa.config import RLAAConfig

__all__ = ["RLAAConfig"]
