"""SimCLR (Chen et al. 2020, arXiv 2002.05709) on our frames: two augmented views of each frame,
a ResNet backbone, a projection head, and the NT-Xent loss (the seed's Alg. 4).

The head is FC + BN + ReLU + FC to ``latent_size`` (64 by default): the seed compares frames by
the cosine of these 64-d vectors, so this output is also the latent an actor sends. The
augmentations are the seed's softer set, batched in torch: random resized crop with area share in
[``crop_scale_min``, 1] and aspect ratio in [3/4, 4/3], horizontal flip (p 0.5), colour jitter of
brightness, contrast and saturation by factors in [0.6, 1.4] (p 0.8), Gaussian blur with sigma in
[0.1, 2] px and a kernel a tenth of the frame (p 0.5).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.encoders.autoencoders import FrameModel
from modec.encoders.config import EncoderConfig
from modec.encoders.networks import ResNet

GREY = torch.tensor([0.299, 0.587, 0.114])


def nt_xent(z: Tensor, temperature: float) -> Tensor:
    """NT-Xent over 2N projections, rows 2k and 2k+1 the two views of frame k: the mean over
    every row i of -log(exp(s_ij / t) / sum over k != i of exp(s_ik / t)), j its pair."""
    z = F.normalize(z, dim=-1)
    n2 = z.shape[0]
    similarity = (z @ z.T) / temperature
    similarity = similarity.masked_fill(torch.eye(n2, dtype=torch.bool, device=z.device), -math.inf)
    pair = torch.arange(n2, device=z.device) ^ 1  # 0<->1, 2<->3, ...
    return F.cross_entropy(similarity, pair)


def augment(x: Tensor, crop_scale_min: float, generator: torch.Generator | None = None) -> Tensor:
    """One random view of each frame of ``x`` (B, 3, S, S) in [0, 1]."""
    b, _, side, _ = x.shape

    def uniform(low: float, high: float, *shape: int) -> Tensor:
        return torch.empty(*shape or (b,)).uniform_(low, high, generator=generator)

    # random resized crop and flip, as one affine sampling grid per frame
    area = uniform(crop_scale_min, 1.0)
    ratio = torch.exp(uniform(math.log(3 / 4), math.log(4 / 3)))
    width = torch.sqrt(area * ratio).clamp(max=1.0)
    height = torch.sqrt(area / ratio).clamp(max=1.0)
    cx = (1 - width) * uniform(-1.0, 1.0)
    cy = (1 - height) * uniform(-1.0, 1.0)
    flip = torch.where(uniform(0.0, 1.0) < 0.5, -1.0, 1.0)
    theta = torch.zeros(b, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2] = width * flip, cx
    theta[:, 1, 1], theta[:, 1, 2] = height, cy
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    x = F.grid_sample(x, grid, mode="bilinear", padding_mode="reflection", align_corners=False)
    # colour jitter: brightness, contrast, saturation
    jitter = (uniform(0.0, 1.0) < 0.8)[:, None, None, None]
    bright, contrast, saturate = (uniform(0.6, 1.4)[:, None, None, None] for _ in range(3))
    y = x * bright
    grey = (y * GREY[None, :, None, None]).sum(1, keepdim=True)
    y = (y - grey.mean((2, 3), keepdim=True)) * contrast + grey.mean((2, 3), keepdim=True)
    grey = (y * GREY[None, :, None, None]).sum(1, keepdim=True)
    y = (y - grey) * saturate + grey
    x = torch.where(jitter, y.clamp(0.0, 1.0), x)
    # Gaussian blur, a separable kernel per frame
    radius = max(1, side // 20)
    offsets = torch.arange(-radius, radius + 1, dtype=x.dtype)
    sigma = uniform(0.1, 2.0)
    kernel = torch.exp(-0.5 * (offsets[None] / sigma[:, None]).square())
    kernel = kernel / kernel.sum(1, keepdim=True)
    blur = (uniform(0.0, 1.0) < 0.5)[:, None, None, None]
    k = kernel.repeat_interleave(3, 0)  # (3B, 2r+1): one kernel per channel of each frame
    flat = x.reshape(1, 3 * b, side, side)
    flat = F.conv2d(F.pad(flat, (radius, radius, 0, 0), mode="reflect"), k[:, None, None, :], groups=3 * b)
    flat = F.conv2d(F.pad(flat, (0, 0, radius, radius), mode="reflect"), k[:, None, :, None], groups=3 * b)
    return torch.where(blur, flat.reshape(x.shape), x)


class SimCLR(FrameModel):
    """``simclr-resnet18`` / ``simclr-resnet50``: a backbone and its projection head."""

    DEPTH = "resnet18"

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        self.backbone = ResNet(self.DEPTH)
        self.head = nn.Sequential(
            nn.Linear(self.backbone.features, config.projection_hidden),
            nn.BatchNorm1d(config.projection_hidden),
            nn.ReLU(),
            nn.Linear(config.projection_hidden, config.latent_size),
        )
        self.generator = torch.Generator().manual_seed(0)

    def contrastive_loss(self, x: Tensor, generator: torch.Generator) -> Tensor:
        views = torch.stack([augment(x, self.config.crop_scale_min, generator) for _ in range(2)], 1)
        z = self.head(self.backbone(views.flatten(0, 1)))  # rows 2k, 2k+1: frame k's two views
        return nt_xent(z, self.config.temperature)

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        return self.contrastive_loss(x, self.generator), {}

    @torch.no_grad()
    def evaluate(self, x: Tensor, step: int) -> dict[str, float]:
        """``val_loss``: NT-Xent on two views of held-out frames (the model in eval mode), the same
        views at every evaluation."""
        loss = self.contrastive_loss(x, torch.Generator().manual_seed(1))
        return {"val_loss": float(loss)}

    @torch.no_grad()
    def calibrate(self, batches: list[Tensor]) -> None:
        """Batch norms' running statistics recomputed as the plain average over ``batches`` of
        training views (Wu and Johnson 2021, "precise BN"): the momentum averages lag far behind
        the weights early in training, and held-out frames would be normalised by stale ones."""
        norms = [m for m in self.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
        momenta = [m.momentum for m in norms]
        for m in norms:
            m.reset_running_stats()
            m.momentum = None  # a cumulative average
        was_training = self.training
        self.train()
        generator = torch.Generator().manual_seed(2)
        for x in batches:
            views = torch.cat([augment(x, self.config.crop_scale_min, generator) for _ in range(2)])
            self.head(self.backbone(views))
        self.train(was_training)
        for m, momentum in zip(norms, momenta, strict=True):
            m.momentum = momentum

    def encode(self, x: Tensor) -> Tensor:
        return self.head(self.backbone(x))


class SimCLR18(SimCLR):
    NAME = "simclr-resnet18"
    DEPTH = "resnet18"


class SimCLR50(SimCLR):
    NAME = "simclr-resnet50"
    DEPTH = "resnet50"
