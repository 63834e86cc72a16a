"""MoDeC's own hyper-parameters (the base network's SAC settings are ``--sac.*``): one frozen model
and its presets, ``paper`` (Table A.4's sizes and lengths) and ``default`` (sized to finish
``modec up --policy modec`` in minutes on this machine)."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from modec.policies.config import PolicyConfig


class ModecConfig(PolicyConfig):
    """Selector, distillation and device-adapter settings of the ``modec`` policy."""

    POLICY: ClassVar[str] = "modec"

    selector: Literal["a3", "cpu"] = Field(
        default="cpu",
        description=(
            "the module selection network on the device: a3 = Table A.3's conv net on the accelerator "
            "(2.45 ms on Orin, and the adapter's own 0.50 ms CPU call), cpu = an MLP over the state on the "
            "device's CPU, the adapter in the same call (0.52 ms for both on Orin)"
        ),
    )
    base_mask_mix: float | None = Field(
        default=None,
        ge=0,
        le=1,
        description=(
            "share of base-network rows trained under the mask of another budget instead of the executed one; "
            "none: 0.5 under --learning dagger (with the sandwich rule orin@fixed:8 held 99.7% success over "
            "three runs, against 91.3% without), 0 under sac and sac-bc (0.5 of random masks learned far worse "
            "there: see the README)"
        ),
    )
    base_mask_rule: Literal["random", "sandwich"] = Field(
        default="sandwich",
        description=(
            "the masks of the base_mask_mix rows: random = a random feasible mask of a uniformly drawn budget; "
            "sandwich = DS-Net's sandwich rule over budgets (the largest, the smallest or a uniform one, a third "
            "each) with pi_ms's mask for the row's observation at that budget, the mask the device would run"
        ),
    )
    selector_hidden: int = Field(default=256, ge=8, description="width of the selectors' two fc layers (Table A.3)")
    selector_ratio: float = Field(default=1 / 50, gt=0, description="pi_ims updates per env step (seed: 1/300)")
    selector_batch: int = Field(default=300, ge=1, description="pi_ims minibatch (seed: 300)")
    selector_lr: float = Field(default=3e-4, gt=0, description="pi_ims actor and critic learning rate")
    selector_tau: float = Field(
        default=1.0, gt=0, le=1, description="pi_ims target update rate: Table A.4's 'temperature 1.0', a hard copy"
    )
    selector_alpha: float = Field(default=0.05, gt=0, description="pi_ims entropy temperature (fixed)")
    selector_steps: int | None = Field(default=None, ge=1, description="env steps pi_ims trains for; none: all run")
    miss_penalty: float = Field(default=2.0, ge=0, description="R_ims = task reward - miss_penalty * deadline_miss")
    distill_ratio: float = Field(default=1 / 50, gt=0, description="pi_ms distillation updates per env step")
    distill_batch: int = Field(default=64, ge=1, description="observations per distillation update (x every k)")
    distill_lr: float = Field(default=1e-3, gt=0, description="pi_ms learning rate")
    distill_start: int = Field(default=2_000, ge=0, description="env steps before distillation starts")
    distill_steps: int | None = Field(default=None, ge=1, description="env steps pi_ms trains for; none: all run")
    adapter_samples: int = Field(default=1_000, ge=16, description="latency samples per device adapter fit (seed: 1e3)")
    adapter_batch: int = Field(default=16, ge=1, description="adapter minibatch (seed: 16)")
    adapter_epochs: int = Field(default=100, ge=1, description="adapter epochs per fit (seed: 100)")
    adapter_lr: float = Field(default=1e-3, gt=0, description="adapter learning rate (seed: 1e-3)")
    adapter_hidden: int = Field(default=32, ge=4, description="adapter MLP width")
    adapter_quantile: float = Field(
        default=0.97, gt=0.5, lt=1, description="the adapter keeps this share of its samples' latency within its bound"
    )
    adapter_refit_every: int = Field(
        default=5_000, ge=0, description="refit a device's adapter after this many of its new steps; 0 = never"
    )
    train: tuple[Literal["base", "selector", "distill", "adapter"], ...] = Field(
        default=("base", "selector", "distill", "adapter"),
        description='what is trained, e.g. ["adapter"] to add a device while everything else stays',
    )


MODEC_PRESETS: dict[str, ModecConfig] = {
    "small": ModecConfig(),  # the default: `modec up --policy modec` in minutes here
    # Table A.4: pi_ims every 300 steps at batch 300 for 1e7 steps, then pi_ms for 1e6; lr 1e-4
    "paper": ModecConfig(
        selector="a3",
        base_mask_mix=0.0,  # the seed trains the base under the executed masks only
        selector_ratio=1 / 300,
        selector_batch=300,
        selector_lr=1e-4,
        selector_steps=10_000_000,
        distill_start=10_000_000,
        distill_steps=1_000_000,
        distill_lr=1e-4,
    ),
}
ModecConfig.PRESETS = MODEC_PRESETS
