"""D2NN (Table A.7): the policy's own settings (``--d2nn.*``) and presets (``--d2nn-preset``).

The regular nodes (the soft-modular base network) train by SAC with ``--sac.*``: Table A.7's
"batch 60, temperature 0.005, train frequency 12, lr 1e-4" for them is the ``paper`` SAC preset.
The fields here are the control nodes' (Table A.7's second column: batch 300, "temperature 1.0",
train frequency 300, lr 1e-4, 1e7 timesteps), the reward shaping's and the latency table's.
"""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field, model_validator

from modec.errors import ConfigError
from modec.policies.config import LatencyTableConfig


class D2NNConfig(LatencyTableConfig):
    """Settings of the ``d2nn`` policy beyond its base network's SAC (``--sac.*``)."""

    POLICY: ClassVar[str] = "d2nn"

    control_hidden: int = Field(default=256, ge=8, description="width of each control node's two fc layers (A.3)")
    control_ratio: float = Field(default=1 / 50, gt=0, description="control-node updates per env step (seed: 1/300)")
    control_batch: int = Field(default=300, ge=1, description="control-node minibatch (seed: 300)")
    control_lr: float = Field(default=3e-4, gt=0, description="control nodes' Adam learning rate (seed: 1e-4)")
    control_tau: float = Field(
        default=1.0, gt=0, le=1, description="control target update rate: Table A.7's 'temperature 1.0', a hard copy"
    )
    control_alpha: float = Field(
        default=0.1, gt=0, description="soft Q-learning temperature: acting draws a subset with p ~ exp(Q / alpha)"
    )
    control_steps: int | None = Field(
        default=None, ge=1, description="env steps the control nodes train for; none: the whole run (seed: 1e7)"
    )
    miss_penalty: float = Field(
        default=2.0, ge=0, description="R_ctrl = r - lambda * executed_fraction - miss_penalty * deadline_miss"
    )
    miss_target: float = Field(
        default=0.05, gt=0, lt=1, description="deadline-miss rate the usage penalty lambda is steered to (dual ascent)"
    )
    lambda_init: float = Field(default=0.0, ge=0, description="usage penalty lambda at the start (reward units)")
    lambda_max: float = Field(default=10.0, gt=0, description="lambda is kept within [0, lambda_max]")
    dual_lr: float = Field(
        default=0.5, gt=0, description="lambda += dual_lr * (recent miss rate - miss_target) per control update"
    )
    dual_window: int = Field(
        default=1_000, ge=1, description="latest rows decided by the control nodes that the recent miss rate is over"
    )

    @model_validator(mode="after")
    def _check(self) -> D2NNConfig:
        if self.lambda_init > self.lambda_max:
            raise ConfigError(
                f"d2nn.lambda_init = {self.lambda_init} exceeds d2nn.lambda_max = {self.lambda_max}: "
                "lower --d2nn.lambda-init or raise --d2nn.lambda-max"
            )
        return self


D2NNConfig.PRESETS = {
    "small": D2NNConfig(),  # the default: `modec up --policy d2nn` in minutes here
    # Table A.7's control nodes: every 300 steps at batch 300, lr 1e-4, hard target copy, 1e7 steps
    "paper": D2NNConfig(control_ratio=1 / 300, control_batch=300, control_lr=1e-4, control_steps=10_000_000),
}
__all__ = ["D2NNConfig"]
