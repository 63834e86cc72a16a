"""Shapes, and the pieces with known answers: NT-Xent, the IMQ MMD, the MAF, the jigsaw shuffle."""

from __future__ import annotations

import math

import pytest
import torch

from modec.encoders import ENCODER_NAMES, EncoderConfig, make_model
from modec.encoders.autoencoders import JigsawVAE, gaussian_kl, imq_mmd
from modec.encoders.costs import encoder_unit, on_device_parameters
from modec.encoders.flow import MAF
from modec.encoders.simclr import augment, nt_xent
from modec.errors import ConfigError

TINY = EncoderConfig(image_size=16, latent_size=8, batch_size=4, projection_hidden=16)


@pytest.mark.parametrize("name", ENCODER_NAMES)
def test_every_encoder_maps_frames_to_its_latent_and_trains_a_step(name: str) -> None:
    torch.manual_seed(0)
    model = make_model(name, TINY)
    model.make_optimisers()
    x = torch.rand(4, 3, 16, 16)
    before = [p.detach().clone() for p in model.parameters()]
    for phase in model.PHASES:
        stats = model.train_step(x, 0, phase)
        assert all(math.isfinite(v) for v in stats.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    model.eval()
    assert model.encode(x).shape == (4, 8)
    reconstruction = model.reconstruct(x)
    assert (reconstruction is None) == name.startswith("simclr")
    if reconstruction is not None:
        assert reconstruction.shape == x.shape and reconstruction.min() >= 0 and reconstruction.max() <= 1
    assert "val_loss" in model.evaluate(x, 0)
    unit = encoder_unit(model, 16)
    assert unit.macs > 0 and unit.calls == 1
    assert 0 < on_device_parameters(model, 16) < sum(p.numel() for p in model.parameters()) or name.startswith("simclr")


def test_the_autoencoders_have_the_seeds_size_at_its_frame_size() -> None:
    seed = EncoderConfig.preset("seed")
    for name in ("vae", "beta-vae", "wae-mmd", "jigsaw-vae"):
        assert 1.8e6 < sum(p.numel() for p in make_model(name, seed).parameters()) < 2.0e6


def test_nt_xent_has_its_known_values() -> None:
    # two frames, each view identical to its pair and orthogonal to the other frame's
    z = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    t = 0.5
    expected = -math.log(math.exp(1 / t) / (math.exp(1 / t) + 2 * math.exp(0)))
    assert nt_xent(z, t).item() == pytest.approx(expected, rel=1e-6)
    # identical projections everywhere: chance, log(2N - 1)
    assert nt_xent(torch.ones(6, 3), 0.3).item() == pytest.approx(math.log(5), rel=1e-6)


def test_the_imq_mmd_tells_a_shifted_sample_from_a_fresh_one() -> None:
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(256, 4, generator=g), torch.randn(256, 4, generator=g)
    same, shifted = imq_mmd(a, b, 8.0).item(), imq_mmd(a, b + 2.0, 8.0).item()
    assert abs(same) < 0.01 < shifted


def test_gaussian_kl_is_zero_at_its_prior_and_known_off_it() -> None:
    mu, log_var = torch.zeros(3, 5), torch.zeros(3, 5)
    assert gaussian_kl(mu, log_var).item() == 0.0
    assert gaussian_kl(mu + 1.0, log_var).item() == pytest.approx(2.5)
    assert gaussian_kl(mu + 1.0, log_var, prior_mu=torch.ones(5)).item() == 0.0


def test_the_flow_is_autoregressive_and_a_density() -> None:
    torch.manual_seed(0)
    flow = MAF(dim=4, blocks=1, hidden=16)
    z = torch.randn(1, 4, requires_grad=True)
    mu, _ = flow.blocks[0](z)
    jacobian = torch.stack([torch.autograd.grad(mu[0, i], z, retain_graph=True)[0][0] for i in range(4)])
    assert torch.all(jacobian.triu() == 0)  # output i sees only inputs before i
    # exact density in 1-d: integrates to one
    flow1 = MAF(dim=1, blocks=2, hidden=8)
    grid = torch.linspace(-12, 12, 20001)[:, None]
    with torch.no_grad():
        mass = flow1.log_prob(grid).exp().sum() * (grid[1] - grid[0])
    assert mass.item() == pytest.approx(1.0, abs=1e-3)


def test_the_jigsaw_shuffle_moves_whole_tiles_and_the_identity_moves_none() -> None:
    model = JigsawVAE(EncoderConfig(image_size=16, latent_size=4, tiles=4, permutations=3))
    x = torch.arange(2 * 3 * 16 * 16, dtype=torch.float32).reshape(2, 3, 16, 16)
    assert torch.equal(model.shuffle(x, torch.tensor([0, 0])), x)
    shuffled = model.shuffle(x, torch.tensor([1, 2]))
    tiles = lambda t: sorted(t[:, r : r + 4, c : c + 4].sum().item() for r in range(0, 16, 4) for c in range(0, 16, 4))  # noqa: E731
    for i in range(2):
        assert not torch.equal(shuffled[i], x[i]) and tiles(shuffled[i]) == tiles(x[i])


def test_augmented_views_stay_images_and_differ() -> None:
    x = torch.rand(8, 3, 16, 16)
    g = torch.Generator().manual_seed(0)
    a, b = augment(x, 0.6, g), augment(x, 0.6, g)
    assert a.shape == x.shape and a.min() >= 0 and a.max() <= 1
    assert not torch.allclose(a, b)


def test_bad_encoder_settings_name_the_fix() -> None:
    with pytest.raises(ConfigError, match="image_size"):
        EncoderConfig(image_size=40)
    with pytest.raises(ConfigError, match="conv_channels"):
        EncoderConfig(conv_channels=(8, 8))
    with pytest.raises(ConfigError, match="unknown encoder"):
        make_model("pca", TINY)
