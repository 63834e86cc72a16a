"""DS-Net (Tables A.8, A.9): the policy's own settings (``--dsnet.*``) and presets (``--dsnet-preset``).

Only what is DS-Net's own lives here: the slimmable actor's widths and activation, the share of
minibatch rows trained at other widths, and how each device's latency per width is learned
(``latency_*``, from :class:`modec.policies.config.LatencyTableConfig`). The width ratios themselves are
the seed's five, fixed (:data:`modec.policies.dsnet.networks.RATIOS`). The SAC that trains the
actor is ``--sac.*``: ``--sac-preset paper`` carries the seed's Table A.9 values for DS-Net (lr 1e-4,
tau 0.005, gamma 0.99, train frequency 12 with one gradient step = ratio 1/12, batch 60, buffer 1e5).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from modec.errors import ConfigError
from modec.policies.config import LatencyTableConfig


class DSNetConfig(LatencyTableConfig):
    """Settings of the ``dsnet`` policy beyond its SAC (``--sac.*``).

    Defaults are the seed's topology (Table A.8): state encoder 256, layer 1 two 256-wide
    convs (fc layers on the state), layer 2 two 512-wide ones, then 512-d fc and 256-d fc x 2.
    The cost model charges the pixel twin at exactly these widths, so changing them changes the
    timing problem too: keep the defaults for any comparison. The seed's SAC values for DS-Net
    (lr 1e-4, tau 0.005, train frequency 12, batch 60, buffer 1e5) are ``--sac-preset paper``.
    """

    POLICY: ClassVar[str] = "dsnet"

    encoder_width: int = Field(default=256, ge=8, description="state encoder width ([6x6, 2, 256] on pixels)")
    block_widths: tuple[int, int] = Field(
        default=(256, 512), description="width of layer 1's and layer 2's two convs ([3x3, 1, C] x 2; fc on the state)"
    )
    fc_widths: tuple[int, ...] = Field(
        default=(512, 256, 256), description="the fc layers before the action's mean and log-std (512-d, 256-d x 2)"
    )
    activation: Literal["swish", "relu"] = Field(
        default="swish",
        description="hidden activation: swish (Table A.8, as every other network here) or relu (Table A.9)",
    )
    width_mix: float = Field(
        default=0.5,
        ge=0,
        le=1,
        description=(
            "share of SAC rows trained at another width than they ran at, drawn by the sandwich rule: "
            "the largest, the smallest or a uniformly random ratio, a third each"
        ),
    )

    @model_validator(mode="after")
    def _widths(self) -> DSNetConfig:
        if min(self.block_widths) < 8:
            raise ConfigError(f"dsnet.block_widths = {self.block_widths}: each must be >= 8, e.g. (256, 512)")
        if not self.fc_widths or min(self.fc_widths) < 8:
            raise ConfigError(f"dsnet.fc_widths = {self.fc_widths}: give at least one width, each >= 8")
        return self


DSNetConfig.PRESETS = {
    # DS-Net's own settings cost nothing to keep at the seed's values on this machine: what makes a
    # run short or long is --sac-preset (small here, paper for Table A.9's SAC)
    "small": DSNetConfig(),
    # Table A.8's shapes; the seed gives no latency-sampling budget for DS-Net: MoDeC's adapter
    # budget (Table A.4: 1e3 samples per device), so both learn a device from as many samples
    "paper": DSNetConfig(latency_samples=1_000),
}
__all__ = ["DSNetConfig"]
