"""Settings of an image encoder and its offline training (seed 002), with named presets.

``small`` (the default) is sized for this 2-core machine; ``seed`` is the seed's (128 px frames,
batch 1024, 3000 epochs: Table 1's ~1.9 M-parameter autoencoders; not meant to finish here). A
preset is a starting point that single settings (``--encoder.latent-size 32``) override.

Where the seed is silent these values are ours, chosen and said here:

* the autoencoder trunk (4 conv + 3 linear, ReLU, mirrored decoder): 4x4 stride-2 convolutions of
  ``conv_channels`` (32, 32, 64, 64), then fc widths ``fc_hidden`` (192, 128) and the latent head.
  At 128 px that is 1.88 M parameters encoder and decoder together (the seed's "1.9 M"); at the
  actors' 64 px the first fc shrinks and the whole is 0.71 M;
* reconstruction is the squared error summed over an image's pixels (values in [0, 1]), the
  Gaussian likelihood of the VAEs; Table 2's "cumulative loss" reads as that sum, so the report
  gives it per image;
* beta-VAE (Burgess et al. 2018, arXiv 1804.03599): gamma 1000 and C rising linearly from 0 to
  ``capacity_max`` 25 nats over ``capacity_steps``, their values for dSprites;
* VCAE (Braithwaite et al. 2020): noise std 0.1 around the code, lambda 1, target variance v 1;
  MAF of 5 MADE blocks of 256 units (Papamakarios et al. 2017), trained afterwards by NLL;
* WAE-MMD (Tolstikhin et al. 2018): lambda 100, prior N(0, 1) so z_var 1, C = 2 z_dim z_var;
* AAE (Makhzani et al. 2016, section 6's unsupervised clustering): 16 clusters, cluster-head
  distance margin 1.0, discriminators of 2 x 256 units;
* Jigsaw-VAE (Taghanaki et al. 2020, arXiv 2005.05496): a fixed set of 8 permutations of the 4x4
  tiles (the identity first), one mixture component per permutation;
* SimCLR (Chen et al. 2020): temperature 0.3 (Table 3), projection FC + BN + ReLU + FC to the
  latent; colour jitter 0.4 brightness/contrast/saturation with probability 0.8, blur probability
  0.5 ("softer" than the original, as the seed settled on); backbones from scratch.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from modec.errors import ConfigError

ENCODER_NAMES = (
    "vae",
    "beta-vae",
    "aae",
    "wae-mmd",
    "vcae-maf",
    "jigsaw-vae",
    "simclr-resnet18",
    "simclr-resnet50",
)
"""What ``modec encoders train NAME`` accepts."""

EncoderName = Literal[
    "vae", "beta-vae", "aae", "wae-mmd", "vcae-maf", "jigsaw-vae", "simclr-resnet18", "simclr-resnet50"
]


class EncoderConfig(BaseModel):
    """An encoder's shape and its training hyper-parameters (``--encoder.*``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    PRESETS: ClassVar[dict[str, EncoderConfig]] = {}

    image_size: int = Field(64, description="frame side in px the encoder takes (the actors' render size)")
    latent_size: int = Field(64, description="size of the latent the actor sends")
    conv_channels: tuple[int, ...] = Field((32, 32, 64, 64), description="autoencoder: the 4 convs' channels")
    fc_hidden: tuple[int, ...] = Field((192, 128), description="autoencoder: the fc widths before the latent")
    batch_size: int = Field(128, description="frames per gradient step")
    contrastive_batch_size: int | None = Field(
        None, description="simclr: frames per step (each seen twice); none means batch_size"
    )
    epochs: int = Field(10, description="passes over the training frames")
    lr: float = Field(1e-3, description="Adam learning rate")
    # beta-VAE
    gamma: float = Field(1000.0, description="beta-vae: weight of |KL - C|")
    capacity_max: float = Field(25.0, description="beta-vae: the capacity C reached at the end of its schedule")
    capacity_steps: int = Field(10_000, description="beta-vae: steps over which C rises from 0 to capacity_max")
    # VCAE and its flow
    noise_std: float = Field(0.1, description="vcae-maf: std of the fixed noise added to the code")
    variance_weight: float = Field(1.0, description="vcae-maf: lambda of lambda |var(z) - v|")
    target_variance: float = Field(1.0, description="vcae-maf: v, the variance the code is held to")
    flow_blocks: int = Field(5, description="vcae-maf: MADE blocks of the masked autoregressive flow")
    flow_hidden: int = Field(256, description="vcae-maf: hidden units of each MADE block")
    flow_epochs: int = Field(10, description="vcae-maf: passes of the flow's own training, after the autoencoder")
    # WAE-MMD
    mmd_weight: float = Field(100.0, description="wae-mmd: lambda of the MMD penalty")
    prior_variance: float = Field(1.0, description="wae-mmd: z_var of the N(0, z_var) prior (C = 2 z_dim z_var)")
    # AAE
    clusters: int = Field(16, description="aae: categories of the categorical prior")
    cluster_margin: float = Field(1.0, description="aae: cluster heads closer than this are pushed apart")
    # Jigsaw-VAE
    permutations: int = Field(8, description="jigsaw-vae: tile permutations (and prior components), identity first")
    tiles: int = Field(4, description="jigsaw-vae: the frame is cut into tiles x tiles pieces")
    # SimCLR
    temperature: float = Field(0.3, description="simclr: NT-Xent temperature (Table 3's best)")
    projection_hidden: int = Field(256, description="simclr: width of the projection head's hidden layer")
    crop_scale_min: float = Field(0.6, description="simclr: smallest random-crop area share (the seed's [0.6, 1])")

    @model_validator(mode="after")
    def _check(self) -> EncoderConfig:
        def fail(name: str, rule: str) -> None:
            raise ConfigError(f"encoder.{name} = {getattr(self, name)!r}: must be {rule}")

        if self.image_size < 16 or self.image_size % 16:
            fail("image_size", "a multiple of 16, at least 16 (four stride-2 convolutions), e.g. 64")
        if self.latent_size < 2:
            fail("latent_size", ">= 2")
        if len(self.conv_channels) != 4 or min(self.conv_channels) < 1:
            fail("conv_channels", "four positive channel counts (the seed's 4 convolutions)")
        if len(self.fc_hidden) != 2 or min(self.fc_hidden) < 1:
            fail("fc_hidden", "two positive widths (with the latent head, the seed's 3 linear layers)")
        for name in ("batch_size", "epochs", "capacity_steps", "flow_blocks", "flow_hidden", "projection_hidden"):
            if getattr(self, name) < 1:
                fail(name, ">= 1")
        if self.contrastive_batch_size is not None and self.contrastive_batch_size < 2:
            fail("contrastive_batch_size", ">= 2 (a frame's negatives are the batch's other frames)")
        if self.batch_size < 2:
            fail("batch_size", ">= 2 (MMD, batch statistics and contrastive pairs need two frames)")
        for name in ("lr", "gamma", "noise_std", "target_variance", "mmd_weight", "prior_variance", "temperature"):
            if not getattr(self, name) > 0:
                fail(name, "> 0")
        if self.clusters < 2:
            fail("clusters", ">= 2")
        if self.image_size % self.tiles or self.tiles < 2:
            fail("tiles", f">= 2 and a divisor of image_size ({self.image_size})")
        if not 1 <= self.permutations <= 10_000:
            fail("permutations", "in [1, 10000]")
        if not 0 < self.crop_scale_min <= 1:
            fail("crop_scale_min", "in (0, 1]")
        return self

    def batch_for(self, name: str) -> int:
        """The minibatch of encoder ``name``: SimCLR's own where one is set."""
        if name.startswith("simclr") and self.contrastive_batch_size is not None:
            return self.contrastive_batch_size
        return self.batch_size

    @classmethod
    def preset(cls, name: str) -> EncoderConfig:
        if name not in cls.PRESETS:
            raise ConfigError(f"unknown encoder preset {name!r}; choose one of {sorted(cls.PRESETS)}")
        return cls.PRESETS[name]


EncoderConfig.PRESETS.update(
    {
        "small": EncoderConfig(),
        # the seed's: 128 px Donkey-Car-sized frames, batch 1024 (SimCLR 512, Table 3), 3000 epochs
        "seed": EncoderConfig(
            image_size=128, batch_size=1024, contrastive_batch_size=512, epochs=3000, capacity_steps=100_000
        ),
    }
)
