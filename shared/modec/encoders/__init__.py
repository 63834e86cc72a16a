"""Pretrained image encoders for on-device compression (seed 002).

Frames are mined from Meta-World by :mod:`modec.encoders.frames`; each encoder of
:data:`ENCODER_NAMES` is trained offline on them (:mod:`modec.encoders.training`) and saved as a
safetensors checkpoint (:mod:`modec.encoders.checkpoint`); an actor runs the frozen encoder on its
frames and sends the latent (:mod:`modec.encoders.frozen`).
"""

from __future__ import annotations

from modec.encoders.config import ENCODER_NAMES, EncoderConfig
from modec.errors import ConfigError

__all__ = ["ENCODER_NAMES", "EncoderConfig", "make_model"]


def make_model(name: str, config: EncoderConfig):  # noqa: ANN201 (FrameModel; imported lazily: torch)
    """The untrained model called ``name``; ConfigError listing the names otherwise."""
    from modec.encoders.autoencoders import AUTOENCODERS
    from modec.encoders.simclr import SimCLR18, SimCLR50

    models = {**AUTOENCODERS, SimCLR18.NAME: SimCLR18, SimCLR50.NAME: SimCLR50}
    if name not in models:
        raise ConfigError(f"unknown encoder {name!r}; choose one of {', '.join(ENCODER_NAMES)}")
    return models[name](config)
