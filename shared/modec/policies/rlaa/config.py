"""RL-AA (Tables A.10, A.11): the policy's own settings (``--rlaa.*``) and presets (``--rlaa-preset``).

Only what is RL-AA's own lives here: the low-level network's shape (a trunk of four layers, a head
per depth), the high-level policy's shape and its discrete SAC, the reward R_high it learns from,
and how each device's latency per depth is learned (``latency_*``, from
:class:`modec.policies.config.LatencyTableConfig`). The SAC that trains the low-level policies is
``--sac.*``: ``--sac-preset paper`` gives Table A.11's lr 1e-4 and batch 60; the seed's "train
frequency 1" for RL-AA is ``--sac.replay-ratio 1`` on top of it (the paper SAC preset keeps MoDeC's
1/12).
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from modec.errors import ConfigError
from modec.policies.config import LatencyTableConfig


class RLAAConfig(LatencyTableConfig):
    """Settings of the ``rlaa`` policy beyond its low-level policies' SAC (``--sac.*``).

    Defaults are the seed's topology (Table A.10): trunk layers [6x6, 2, 128 / 256 / 384 / 512],
    each followed by maxpool 2 (fc layers of those widths on the state), a 128-d fc x 2 head per
    depth; the high-level policy's maxpool 4, [6x6, 2, 64], maxpool 2, [6x6, 2, 128], avgpool
    (fc 64, 128 on the state) and 256-d fc x 2. The cost model charges the pixel twin at exactly
    these widths, so changing them changes the timing problem too: keep them for any comparison.
    """

    POLICY: ClassVar[str] = "rlaa"

    trunk_widths: tuple[int, ...] = Field(
        default=(128, 256, 384, 512),
        description="the low-level trunk's layers (channels of [6x6, 2, C] + maxpool 2; fc widths on the state); "
        "low-level policy i runs the first i",
    )
    head_hidden: tuple[int, ...] = Field(
        default=(128, 128), description="each depth's actor head: fc widths before the action's mean and log-std"
    )
    critic_hidden: tuple[int, ...] | None = Field(
        default=None,
        description="the low-level twin critic's fc widths (Table A.10: 128, 128); none: --sac.critic-hidden",
    )
    depth_mix: float = Field(
        default=0.5,
        ge=0,
        le=1,
        description="share of low-level SAC rows trained at a uniformly drawn depth instead of the one that ran",
    )
    high_extractor: tuple[int, int] = Field(
        default=(64, 128), description="the high-level feature extractor (channels of its two convs; fc on the state)"
    )
    high_hidden: tuple[int, ...] = Field(
        default=(256, 256), description="the high-level actor's and critics' fc widths"
    )
    high_ratio: float = Field(default=0.25, gt=0, description="high-level updates per env step (seed: 1)")
    high_batch: int = Field(default=60, ge=1, description="high-level minibatch (seed: 60)")
    high_lr: float = Field(default=3e-4, gt=0, description="high-level actor and critic learning rate (seed: 1e-4)")
    high_tau: float = Field(
        default=1.0, gt=0, le=1, description="high-level target update rate: Table A.11's 'temperature 1', a hard copy"
    )
    high_init_alpha: float = Field(default=1.0, gt=0, description="high-level entropy temperature at the start")
    high_entropy: float = Field(
        default=0.5,
        ge=0,
        lt=1,
        description="the high-level temperature is learned so that the policy keeps this share of the largest "
        "entropy over the depths that fit (log of their number)",
    )
    efficiency: float = Field(
        default=3e-5,
        ge=0,
        description="R_high's efficiency coefficient, per microsecond of charged decision latency (seed: 3e-5)",
    )
    miss_penalty: float = Field(default=2.0, ge=0, description="R_high's penalty per deadline miss (as modec's R_ims)")
    fit_mask: bool = Field(
        default=True,
        description="the high-level policy picks only among depths whose latency bound fits the step's constraint",
    )

    @model_validator(mode="after")
    def _shapes(self) -> RLAAConfig:
        if len(self.trunk_widths) < 2 or min(self.trunk_widths) < 1:
            raise ConfigError(
                f"rlaa.trunk_widths = {self.trunk_widths}: give at least two positive widths, e.g. (128, 256, 384, 512)"
            )
        for name in ("head_hidden", "high_hidden", "high_extractor", "critic_hidden"):
            widths = getattr(self, name)
            if widths is not None and (not widths or min(widths) < 1):
                raise ConfigError(f"rlaa.{name} = {widths}: give at least one width, each >= 1")
        return self

    @property
    def depths(self) -> int:
        """How many low-level policies there are (the trunk's layers)."""
        return len(self.trunk_widths)


RLAAConfig.PRESETS = {
    # the seed's shapes (they are cheap here); the high-level policy trains at a quarter update per
    # env step (the seed: one) and lr 3e-4, so `modec up --policy rlaa` learns within minutes
    "small": RLAAConfig(latency_samples=500),
    # Tables A.10, A.11: train frequency 1, batch 60, lr 1e-4, temperature 1 (read as tau = 1, a hard
    # target copy), critic 128-d fc x 2. The seed gives no latency-sampling budget for RL-AA: MoDeC's
    # adapter budget (Table A.4: 1e3 samples per device), so both learn a device from as many samples
    "paper": RLAAConfig(
        critic_hidden=(128, 128),
        high_ratio=1.0,
        high_batch=60,
        high_lr=1e-4,
        high_tau=1.0,
        latency_samples=1_000,
    ),
}
__all__ = ["RLAAConfig"]
