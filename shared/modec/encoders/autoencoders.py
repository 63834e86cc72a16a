"""The seed's six autoencoders, each an encoder with its own training objective (seed 002, 3.2).

Every model takes frames as float (B, 3, S, S) in [0, 1] and shares the trunk of
:mod:`modec.encoders.networks`. Reconstruction is the squared error summed over an image's pixels
and averaged over the batch (:func:`reconstruction`), the same term in every objective. The
validation loss is each model's whole objective on held-out frames, as the seed's Table 2 gives
it; its ``recon`` part compares the models on equal terms. ``encode`` is the deterministic
latent an actor sends: the posterior mean for the VAEs, the code for WAE and VCAE, cluster head
plus style for the AAE.

What each adds (hyper-parameters and their sources in :mod:`modec.encoders.config`):

* ``vae`` (Kingma and Welling 2014): + KL(q(z|x) || N(0, I));
* ``beta-vae`` (Burgess et al. 2018): + gamma |KL - C|, C rising linearly (the seed's eq. 1);
* ``wae-mmd`` (Tolstikhin et al. 2018): deterministic code, + lambda MMD(prior, codes) with the
  inverse multiquadratic kernel C / (eps + C + |x - y|^2), C = 2 z_dim z_var (the seed's Alg. 3);
* ``vcae-maf`` (Braithwaite et al. 2020): code + fixed noise, + lambda |var(z) - v|; then a masked
  autoregressive flow fitted to the codes by NLL with the autoencoder frozen (the seed's Alg. 2);
* ``aae`` (Makhzani et al. 2016, section 6): a categorical head y and a Gaussian style z; the
  representation is ``heads[y] + z`` (soft y while training); one discriminator matches y to a
  uniform categorical prior, one z to N(0, I); cluster heads closer than a margin are pushed
  apart; per batch a reconstruction, a discriminator and a generator step;
* ``jigsaw-vae`` (Taghanaki et al. 2020): each frame's tiles are shuffled by one of a fixed set of
  permutations drawn uniformly (the identity is the first), the VAE reconstructs the shuffled
  frame, and the prior is a mixture with one learned-mean unit Gaussian per permutation, the KL
  taken to the drawn permutation's component. This is our reading of the paper's "stochastic
  permutation layer" and "mixture prior"; the actor encodes the unshuffled frame.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from modec.encoders.config import EncoderConfig
from modec.encoders.flow import MAF
from modec.encoders.networks import ConvDecoder, ConvEncoder


def reconstruction(x_hat: Tensor, x: Tensor) -> Tensor:
    """Squared error summed over each image's pixels, averaged over the batch."""
    return (x_hat - x).square().flatten(1).sum(1).mean()


def gaussian_kl(mu: Tensor, log_var: Tensor, prior_mu: Tensor | float = 0.0) -> Tensor:
    """KL(N(mu, exp(log_var)) || N(prior_mu, I)), summed over dims, averaged over the batch."""
    return 0.5 * (log_var.exp() + (mu - prior_mu).square() - 1.0 - log_var).sum(1).mean()


class FrameModel(nn.Module):
    """An image encoder and what trains it. Subclasses fill ``NAME``, ``encode`` and ``objective``.

    ``train_step`` takes one minibatch and steps the model's own optimisers; ``evaluate`` gives a
    minibatch's validation figures, ``val_loss`` the one the report and the tests compare.
    """

    NAME: ClassVar[str] = ""
    PHASES: ClassVar[tuple[str, ...]] = ("train",)

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config

    def make_optimisers(self) -> None:
        self.optimiser = torch.optim.Adam(self.parameters(), lr=self.config.lr, fused=True)

    def phase_epochs(self, phase: str) -> int:
        return self.config.epochs

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        raise NotImplementedError

    def train_step(self, x: Tensor, step: int, phase: str = "train") -> dict[str, float]:
        loss, parts = self.objective(x, step)
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        self.optimiser.step()
        return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in parts.items()}}

    def encode(self, x: Tensor) -> Tensor:
        raise NotImplementedError

    def calibrate(self, batches: list[Tensor]) -> None:
        """Before validation and saving: recompute what depends on training batches (batch-norm
        statistics); nothing for a model without batch norms."""

    def reconstruct(self, x: Tensor) -> Tensor | None:
        """The decoder's image of ``encode(x)``; None for a model without a decoder."""
        return None

    @torch.no_grad()
    def evaluate(self, x: Tensor, step: int) -> dict[str, float]:
        """``val_loss``: the model's whole objective (the seed's Table 2 "cumulative loss"), its
        parts (``recon`` is the term every model shares), and ``recon_code``: the reconstruction
        of the deterministic code an actor sends."""
        loss, parts = self.objective(x, step)
        figures = {"val_loss": float(loss), **{k: float(v) for k, v in parts.items()}}
        x_hat = self.reconstruct(x)
        if x_hat is not None:  # a model without a decoder has no recon_code
            figures["recon_code"] = float(reconstruction(x_hat, x))
        return figures


class VAE(FrameModel):
    NAME = "vae"

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = ConvEncoder(c.image_size, c.conv_channels, c.fc_hidden, 2 * c.latent_size)
        self.decoder = ConvDecoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)

    def posterior(self, x: Tensor) -> tuple[Tensor, Tensor]:
        mu, log_var = self.encoder(x).chunk(2, dim=-1)
        return mu, log_var.clamp(-12.0, 8.0)

    def sample(self, mu: Tensor, log_var: Tensor) -> Tensor:
        return mu + torch.randn_like(mu) * (0.5 * log_var).exp()

    def divergence(self, mu: Tensor, log_var: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        kl = gaussian_kl(mu, log_var)
        return kl, {"kl": kl}

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        mu, log_var = self.posterior(x)
        recon = reconstruction(self.decoder(self.sample(mu, log_var)), x)
        penalty, parts = self.divergence(mu, log_var, step)
        return recon + penalty, {"recon": recon, **parts}

    def encode(self, x: Tensor) -> Tensor:
        return self.posterior(x)[0]

    def reconstruct(self, x: Tensor) -> Tensor:
        return self.decoder(self.encode(x))


class BetaVAE(VAE):
    NAME = "beta-vae"

    def capacity(self, step: int) -> float:
        c = self.config
        return c.capacity_max * min(1.0, step / c.capacity_steps)

    def divergence(self, mu: Tensor, log_var: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        kl = gaussian_kl(mu, log_var)
        capacity = self.capacity(step)
        return self.config.gamma * (kl - capacity).abs(), {"kl": kl, "capacity": torch.tensor(capacity)}


def imq_mmd(prior: Tensor, codes: Tensor, scale: float) -> Tensor:
    """The seed's Alg. 3 penalty (before lambda): unbiased MMD^2 between two samples of n codes
    with the kernel ``scale / (eps + scale + |x - y|^2)``."""
    n = prior.shape[0]

    def kernel(a: Tensor, b: Tensor) -> Tensor:
        return scale / (1e-7 + scale + torch.cdist(a, b).square())

    off_diagonal = 1.0 - torch.eye(n, dtype=prior.dtype, device=prior.device)
    within = (kernel(prior, prior) * off_diagonal).sum() + (kernel(codes, codes) * off_diagonal).sum()
    return within / (n * (n - 1)) - 2.0 * kernel(prior, codes).mean()


class WAE(FrameModel):
    NAME = "wae-mmd"

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = ConvEncoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)
        self.decoder = ConvDecoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        c = self.config
        z = self.encoder(x)
        recon = reconstruction(self.decoder(z), x)
        prior = torch.randn_like(z) * math.sqrt(c.prior_variance)
        mmd = imq_mmd(prior, z, 2.0 * c.latent_size * c.prior_variance)
        return recon + c.mmd_weight * mmd, {"recon": recon, "mmd": mmd}

    def encode(self, x: Tensor) -> Tensor:
        return self.encoder(x)

    def reconstruct(self, x: Tensor) -> Tensor:
        return self.decoder(self.encoder(x))


class VCAE(FrameModel):
    """Variance-constrained autoencoder, then its flow (two phases: ``train``, then ``flow``)."""

    NAME = "vcae-maf"
    PHASES = ("train", "flow")

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = ConvEncoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)
        self.decoder = ConvDecoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)
        self.flow = MAF(c.latent_size, c.flow_blocks, c.flow_hidden)

    def make_optimisers(self) -> None:
        autoencoder = [*self.encoder.parameters(), *self.decoder.parameters()]
        self.optimiser = torch.optim.Adam(autoencoder, lr=self.config.lr)
        self.flow_optimiser = torch.optim.Adam(self.flow.parameters(), lr=self.config.lr)

    def phase_epochs(self, phase: str) -> int:
        return self.config.flow_epochs if phase == "flow" else self.config.epochs

    def noisy_code(self, x: Tensor) -> Tensor:
        z = self.encoder(x)
        return z + torch.randn_like(z) * self.config.noise_std

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        c = self.config
        z = self.noisy_code(x)
        recon = reconstruction(self.decoder(z), x)
        spread = (z.var(dim=0).mean() - c.target_variance).abs()
        return recon + c.variance_weight * spread, {"recon": recon, "variance_gap": spread}

    def flow_nll(self, x: Tensor) -> Tensor:
        with torch.no_grad():
            z = self.noisy_code(x)
        return -self.flow.log_prob(z).mean()

    def train_step(self, x: Tensor, step: int, phase: str = "train") -> dict[str, float]:
        if phase != "flow":
            return super().train_step(x, step, phase)
        nll = self.flow_nll(x)
        self.flow_optimiser.zero_grad(set_to_none=True)
        nll.backward()
        self.flow_optimiser.step()
        return {"flow_nll": float(nll.detach())}

    @torch.no_grad()
    def evaluate(self, x: Tensor, step: int) -> dict[str, float]:
        return {**super().evaluate(x, step), "flow_nll": float(self.flow_nll(x))}

    def encode(self, x: Tensor) -> Tensor:
        return self.encoder(x)

    def reconstruct(self, x: Tensor) -> Tensor:
        return self.decoder(self.encoder(x))


def discriminator(n_in: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))


class AAE(FrameModel):
    NAME = "aae"
    ON_DEVICE_PARAMETERS = ("heads",)

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        c = config
        self.encoder = ConvEncoder(c.image_size, c.conv_channels, c.fc_hidden, c.clusters + c.latent_size)
        self.decoder = ConvDecoder(c.image_size, c.conv_channels, c.fc_hidden, c.latent_size)
        self.heads = nn.Parameter(torch.randn(c.clusters, c.latent_size))
        self.d_category = discriminator(c.clusters)
        self.d_style = discriminator(c.latent_size)

    def make_optimisers(self) -> None:
        lr = self.config.lr
        autoencoder = [*self.encoder.parameters(), *self.decoder.parameters(), self.heads]
        self.optimiser = torch.optim.Adam(autoencoder, lr=lr)
        critics = [*self.d_category.parameters(), *self.d_style.parameters()]
        self.critic_optimiser = torch.optim.Adam(critics, lr=lr)
        self.generator_optimiser = torch.optim.Adam(self.encoder.parameters(), lr=lr)

    def split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Soft category (B, clusters) and style (B, latent)."""
        out = self.encoder(x)
        return torch.softmax(out[:, : self.config.clusters], dim=-1), out[:, self.config.clusters :]

    def represent(self, category: Tensor, style: Tensor) -> Tensor:
        return category @ self.heads + style

    def head_penalty(self) -> Tensor:
        """Sum over pairs of cluster heads of max(0, margin - distance)."""
        distance = torch.pdist(self.heads)
        return F.relu(self.config.cluster_margin - distance).sum()

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        category, style = self.split(x)
        recon = reconstruction(self.decoder(self.represent(category, style)), x)
        penalty = self.head_penalty()
        return recon + penalty, {"recon": recon, "head_penalty": penalty}

    def _prior(self, n: int, like: Tensor) -> tuple[Tensor, Tensor]:
        labels = torch.randint(self.config.clusters, (n,), device=like.device)
        return F.one_hot(labels, self.config.clusters).to(like.dtype), torch.randn(n, self.config.latent_size)

    def train_step(self, x: Tensor, step: int, phase: str = "train") -> dict[str, float]:
        stats = super().train_step(x, step, phase)  # reconstruction phase
        ones = torch.ones(x.shape[0], 1)
        zeros = torch.zeros_like(ones)
        category, style = (t.detach() for t in self.split(x))  # regularisation: the discriminators
        real_category, real_style = self._prior(x.shape[0], x)
        critic = (
            F.binary_cross_entropy_with_logits(self.d_category(real_category), ones)
            + F.binary_cross_entropy_with_logits(self.d_category(category), zeros)
            + F.binary_cross_entropy_with_logits(self.d_style(real_style), ones)
            + F.binary_cross_entropy_with_logits(self.d_style(style), zeros)
        )
        self.critic_optimiser.zero_grad(set_to_none=True)
        critic.backward()
        self.critic_optimiser.step()
        category, style = self.split(x)  # generator: the encoder fools both
        fool = F.binary_cross_entropy_with_logits(self.d_category(category), ones) + F.binary_cross_entropy_with_logits(
            self.d_style(style), ones
        )
        self.generator_optimiser.zero_grad(set_to_none=True)
        fool.backward()
        self.generator_optimiser.step()
        return {**stats, "discriminator": float(critic.detach()), "generator": float(fool.detach())}

    def encode(self, x: Tensor) -> Tensor:
        return self.represent(*self.split(x))

    def reconstruct(self, x: Tensor) -> Tensor:
        return self.decoder(self.encode(x))


class JigsawVAE(VAE):
    NAME = "jigsaw-vae"
    orders: Tensor  # a buffer (register_buffer), declared for the type checker

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__(config)
        tiles = config.tiles * config.tiles
        generator = torch.Generator().manual_seed(0)
        orders = [torch.arange(tiles)] + [
            torch.randperm(tiles, generator=generator) for _ in range(config.permutations - 1)
        ]
        self.register_buffer("orders", torch.stack(orders))
        self.prior_means = nn.Parameter(torch.randn(config.permutations, config.latent_size) * 0.1)
        with torch.no_grad():
            self.prior_means[0].zero_()  # the unshuffled frame's component: N(0, I), like the VAE's

    def shuffle(self, x: Tensor, which: Tensor) -> Tensor:
        """Each image's tiles put in the order ``orders[which[i]]``."""
        t, side = self.config.tiles, x.shape[-1] // self.config.tiles
        b, c = x.shape[:2]
        pieces = x.reshape(b, c, t, side, t, side).permute(0, 2, 4, 1, 3, 5).reshape(b, t * t, c, side, side)
        pieces = pieces[torch.arange(b)[:, None], self.orders[which]]
        return pieces.reshape(b, t, t, c, side, side).permute(0, 3, 1, 4, 2, 5).reshape(x.shape)

    def objective(self, x: Tensor, step: int) -> tuple[Tensor, dict[str, Tensor]]:
        which = torch.randint(self.config.permutations, (x.shape[0],))
        shuffled = self.shuffle(x, which)
        mu, log_var = self.posterior(shuffled)
        recon = reconstruction(self.decoder(self.sample(mu, log_var)), shuffled)
        kl = gaussian_kl(mu, log_var, self.prior_means[which])
        return recon + kl, {"recon": recon, "kl": kl}


AUTOENCODERS: dict[str, type[FrameModel]] = {m.NAME: m for m in (VAE, BetaVAE, AAE, WAE, VCAE, JigsawVAE)}
