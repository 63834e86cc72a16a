"""DRNet (Tables A.5, A.6): the policy's own settings (``--drnet.*``) and presets (``--drnet-preset``).

Only what is DRNet's own lives here: the cells' shape (stem, cell widths, intermediate nodes,
RouterNet width, actor head), the usage penalty's Lagrange multiplier and how it is steered, the
share of rows trained under random gates, and how each device's latency per conv branch is learned
(``latency_*``, from :class:`modec.policies.config.LatencyTableConfig`). The SAC that trains it is
``--sac.*``: ``--sac-preset paper`` carries Table A.6's values (lr 1e-4, tau 0.005, gamma 0.99,
train frequency 12 with one gradient step = ratio 1/12, batch 60, buffer 1e5); its critic heads are
``--sac.critic-hidden`` (256-d fc x 2 in every preset but ``tiny``, as Table A.5 says).
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from modec.errors import ConfigError
from modec.policies.config import LatencyTableConfig


class DRNetConfig(LatencyTableConfig):
    """Settings of the ``drnet`` policy beyond its SAC (``--sac.*``).

    Defaults are the seed's topology (Table A.5): 2 cells of 1 input node and 4 intermediate nodes,
    conv branches [3x3, 1, 128] in cell 1 and [3x3, 1, 256] in cell 2 (fc layers on the state),
    RouterNets of the same width with a 16-d fc, actor head 256-d fc x 2. The cost model charges the
    pixel twin at exactly these widths, so changing them changes the timing problem too: keep the
    defaults for any comparison. On the state the cells' fc widths are ``state_widths`` when given
    (the ``small`` preset: 128 and 128), charged as the twin all the same.
    """

    POLICY: ClassVar[str] = "drnet"

    stem_width: int = Field(
        default=64,
        ge=8,
        description="stem width: [6x6, 2, 64] + maxpool 4 on pixels (not in the seed), fc on the state",
    )
    cell_widths: tuple[int, ...] = Field(
        default=(128, 256), description="each cell's branch and RouterNet width (one entry per cell; seed: 128, 256)"
    )
    state_widths: tuple[int, ...] | None = Field(
        default=None,
        description=(
            "on the state, each cell's fc width (one entry per cell); none: cell_widths. The cost model charges "
            "the pixel twin at cell_widths either way, as MoDeC's state modules (--net.hidden) are charged at "
            "Table A.2's channels"
        ),
    )
    nodes: int = Field(
        default=4,
        ge=1,
        le=8,
        description="intermediate nodes per cell; node j reads the input and every node before it",
    )
    router_hidden: int = Field(default=16, ge=2, description="the RouterNet's fc width (Table A.5's 16-d fc)")
    head_hidden: tuple[int, ...] = Field(default=(256, 256), description="actor head fc widths (256-d fc x 2)")
    budget_gain: float = Field(
        default=8.0,
        gt=0,
        description=(
            "initial slope of each gate's logit in the router's budget feature: a fresh router asks for the conv "
            "branches that fit, in connection order"
        ),
    )
    random_gate_share: float = Field(
        default=0.25,
        ge=0,
        lt=1,
        description="share of actor rows trained under random gates of any usage (the router learns from the rest)",
    )
    overshoot_target: float = Field(
        default=0.05,
        gt=0,
        lt=1,
        description="share of decisions whose router request may exceed the constraint (the guard closes the excess)",
    )
    penalty_init: float | None = Field(
        default=None,
        gt=0,
        description="lambda at the start (ms over budget priced per unused ms); none: (1 - target) / target",
    )
    penalty_lr: float = Field(
        default=0.02, gt=0, description="dual ascent: log(lambda) += penalty_lr * (overshoot - target) per update"
    )
    penalty_max: float = Field(default=1e3, gt=0, description="lambda is kept within [1e-3, penalty_max]")

    @model_validator(mode="after")
    def _check(self) -> DRNetConfig:
        if not self.cell_widths or min(self.cell_widths) < 8:
            raise ConfigError(f"drnet.cell_widths = {self.cell_widths}: give one width per cell, each >= 8")
        if self.state_widths is not None and (
            len(self.state_widths) != len(self.cell_widths) or min(self.state_widths) < 8
        ):
            raise ConfigError(
                f"drnet.state_widths = {self.state_widths}: give one width per cell "
                f"({len(self.cell_widths)}, as cell_widths), each >= 8"
            )
        if not self.head_hidden or min(self.head_hidden) < 8:
            raise ConfigError(f"drnet.head_hidden = {self.head_hidden}: give at least one width, each >= 8")
        if self.initial_penalty > self.penalty_max:
            raise ConfigError(
                f"drnet.penalty_init = {self.initial_penalty:g} exceeds drnet.penalty_max = {self.penalty_max}: "
                "lower --drnet.penalty-init or raise --drnet.penalty-max"
            )
        return self

    @property
    def initial_penalty(self) -> float:
        """lambda at the start: ``penalty_init``, or the price at which the usage loss's minimum
        overshoots ``overshoot_target`` of the budgets (a pinball loss's quantile 1 / (1 + lambda))."""
        if self.penalty_init is not None:
            return self.penalty_init
        return (1 - self.overshoot_target) / self.overshoot_target

    def widths(self, pixels: bool) -> tuple[int, ...]:
        """Each cell's width in the network as built: its channels on pixels, its fc width on the state."""
        return self.cell_widths if pixels or self.state_widths is None else self.state_widths

    def shapes(self) -> dict[str, object]:
        """What of these settings shapes the networks (a checkpoint must agree on it)."""
        return self.model_dump(
            mode="json",
            include={"stem_width", "cell_widths", "state_widths", "nodes", "router_hidden", "head_hidden"},
        )


DRNetConfig.PRESETS = {
    # the seed's topology and charges; on the state both cells are 128 wide (MoDeC's state modules'
    # width, --net.hidden), not 128 and 256: a 256-wide second cell makes each update about 1.5x
    # dearer here (38.7 against 26.3 ms at batch 128), and the default run longer than 10 minutes
    "small": DRNetConfig(state_widths=(128, 128)),
    # Tables A.5 and A.6's shapes; the seed gives no latency-sampling budget for DRNet: MoDeC's
    # adapter budget (Table A.4: 1e3 samples per device), so every policy learns a device from as many
    "paper": DRNetConfig(latency_samples=1_000),
}
__all__ = ["DRNetConfig"]
