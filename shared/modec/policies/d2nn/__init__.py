"""D2NN (Table A.7), as a policy builder (not built yet: only its settings exist)."""

from modec.policies.d2nn.config import D2NNConfig

__all__ = ["D2NNConfig"]
