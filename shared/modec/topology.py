"""The soft-modular topology (seed Table A.2): layers, modules, widths and the pixel input size.

Shared by what builds the network (:mod:`modec.policies.networks`) and what charges it (the seed's
pixel twin in :mod:`modec.emulation.twins`, which also calibrates the device cost model), so
neither has to import the other.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator


class ModularNetConfig(BaseModel):
    """The soft-modular topology, the same in both realisations: MLP modules over the state (the
    default on this CPU) or conv modules over pixels; widths are units (state) or channels
    (pixels). The cost model charges the pixel realisation at ``image_size`` (modec.emulation.twins).
    Defaults: the seed's Table A.2, "otherwise" column."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    layers: int = Field(default=4, ge=1, description="modular layers L")
    modules: int = Field(default=4, ge=1, description="modules per layer M")
    hidden: int = Field(
        default=128, ge=8, description="module width of the first half of the layers; the second half is twice it"
    )
    widths: tuple[int, ...] | None = Field(
        default=None, description="module width of each layer instead (one per layer); none means from hidden"
    )
    encoder_width: int = Field(default=64, ge=1, description="state encoder width ([6x6, 2, 64] on pixels)")
    routing_channels: tuple[int, ...] = Field(
        default=(16, 128), description="routing network's stride-2 convs on pixels (one fc stands in on the state)"
    )
    routing_hidden: int = Field(default=128, ge=1, description="routing fc width and task embedding width")
    head_hidden: tuple[int, ...] = Field(default=(256, 256), description="actor head fc widths")
    image_size: int = Field(default=64, ge=8, description="pixel input size, square (and the cost model's)")

    @model_validator(mode="after")
    def _shapes(self) -> ModularNetConfig:
        if self.widths is not None and (len(self.widths) != self.layers or min(self.widths) < 1):
            raise ValueError(f"widths {self.widths} must give one positive width per layer ({self.layers} layers)")
        if not self.head_hidden or not self.routing_channels or min(self.head_hidden + self.routing_channels) < 1:
            raise ValueError("head_hidden and routing_channels need at least one positive width")
        return self

    @property
    def layer_widths(self) -> tuple[int, ...]:
        """Module width per layer: ``widths``, or Table A.2's pattern (128, 128, 256, 256) from ``hidden``."""
        if self.widths is not None:
            return self.widths
        return tuple(self.hidden if layer < self.layers / 2 else 2 * self.hidden for layer in range(self.layers))

    @property
    def routing_outputs(self) -> int:
        return (self.layers - 1) * self.modules * self.modules + self.modules
