"""A masked autoregressive flow (Papamakarios et al. 2017, arXiv 1705.07057) over a latent code.

Each block is a MADE (Germain et al. 2015): a masked MLP whose i-th outputs (a shift ``mu_i`` and a
log-scale ``alpha_i``) see only the inputs before i in the block's order. The density pass maps a
code ``z`` to noise ``u = (z - mu(z)) * exp(-alpha(z))`` in one step, with log-determinant
``-sum(alpha)``; blocks alternate between the natural and the reversed order. VCAE (Braithwaite
et al. 2020) trains it by negative log-likelihood on the frozen encoder's noisy codes, after the
autoencoder (the seed's Alg. 2).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


class MaskedLinear(nn.Linear):
    mask: Tensor  # a buffer (register_buffer), declared for the type checker

    def __init__(self, n_in: int, n_out: int, mask: Tensor) -> None:
        super().__init__(n_in, n_out)
        self.register_buffer("mask", mask.float())

    def forward(self, x: Tensor) -> Tensor:
        return F.linear(x, self.weight * self.mask, self.bias)


class MADE(nn.Module):
    """``forward(z) -> (mu, alpha)``, each (B, D); output i depends on inputs ``order[:i]`` only."""

    def __init__(self, dim: int, hidden: int, reverse: bool) -> None:
        super().__init__()
        order = torch.arange(dim).flip(0) if reverse else torch.arange(dim)
        degree_in = torch.empty(dim, dtype=torch.long)
        degree_in[order] = torch.arange(dim)  # the position of each input in the order
        degree_hidden = torch.arange(hidden) % max(1, dim - 1)
        self.net = nn.Sequential(
            MaskedLinear(dim, hidden, degree_hidden[:, None] >= degree_in[None, :]),
            nn.ReLU(),
            MaskedLinear(hidden, hidden, degree_hidden[:, None] >= degree_hidden[None, :]),
            nn.ReLU(),
            MaskedLinear(hidden, 2 * dim, (degree_in[:, None] > degree_hidden[None, :]).repeat(2, 1)),
        )
        self.dim = dim

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        mu, alpha = self.net(z).split(self.dim, dim=-1)
        return mu, alpha.clamp(-8.0, 8.0)


class MAF(nn.Module):
    """A stack of MADE blocks; ``log_prob(z)`` under a standard normal base density."""

    def __init__(self, dim: int, blocks: int, hidden: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList([MADE(dim, hidden, reverse=i % 2 == 1) for i in range(blocks)])

    def forward(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """``z`` -> noise ``u`` and the log-determinant of that map, (B,)."""
        log_det = torch.zeros(z.shape[0], dtype=z.dtype, device=z.device)
        u = z
        for block in self.blocks:
            mu, alpha = block(u)
            u = (u - mu) * torch.exp(-alpha)
            log_det = log_det - alpha.sum(-1)
        return u, log_det

    def log_prob(self, z: Tensor) -> Tensor:
        u, log_det = self(z)
        return (-0.5 * u.square() - HALF_LOG_2PI).sum(-1) + log_det
