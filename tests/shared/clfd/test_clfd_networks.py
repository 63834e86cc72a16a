"""Seed 001's networks: hypernetworks (HN/CHN), NODE/sNODE targets, regulariser eq. 3.2, initialisers, optimisers."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator

import pytest
import torch

from modec.clfd.config import architecture_preset, preset
from modec.clfd.hypernetworks import (
    INITIALISERS,
    ChunkedHyperNetwork,
    HyperNetwork,
    build_networks,
    initialise,
    make_optimiser,
    regulariser,
)
from modec.clfd.node import NodeField, StableNodeField, odeint, trajectory_loss

ALPHA = 0.5


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """One intra-op thread (the machine's cores are shared); module scope so it also covers ``task0``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def spiral(phase: float = 0.0, radii: tuple[float, ...] = (1.0, 0.7), steps: int = 10) -> tuple[torch.Tensor, ...]:
    """Goal-relative demonstrations (n, T, 2) spiralling into the origin, and their time points (T,)."""
    t = torch.linspace(0.0, 2.0, steps)
    r = torch.tensor(radii)[:, None]
    angle = 2.0 * t + phase
    y = torch.stack([r * torch.exp(-t) * torch.cos(angle), r * torch.exp(-t) * torch.sin(angle)], dim=-1)
    return t, y


def train_task(
    hnet: HyperNetwork, target: NodeField, task: int, t: torch.Tensor, y: torch.Tensor, steps: int, **reg: object
) -> list[float]:
    """Adam on Phi and the current task embedding; ``reg`` = embeddings/targets/beta of the eq. 3.2 regulariser."""
    opt = make_optimiser("adam", [*hnet.phi(), hnet.task_embeddings[task]], lr=3e-3)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        loss = trajectory_loss(target.trajectory(hnet.generate(task), y[:, 0], t), y)
        total = loss + regulariser(hnet, **reg) if reg else loss  # type: ignore[arg-type]
        total.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def tiny_hypernet(kind: str, target: NodeField | StableNodeField) -> HyperNetwork | ChunkedHyperNetwork:
    if kind == "hn":
        return HyperNetwork(target.specs, task_emb_dim=8, hidden=(32, 32))
    return ChunkedHyperNetwork(target.specs, task_emb_dim=8, chunk_emb_dim=4, chunk_size=128, hidden=(32,))


@pytest.fixture(scope="module")
def task0() -> tuple[HyperNetwork, NodeField, list[float]]:
    """A tiny HN + NODE after learning task 0 (one spiral, two demonstrations)."""
    torch.manual_seed(0)
    target = NodeField(2, (16, 16))
    hnet = HyperNetwork(target.specs, task_emb_dim=8, hidden=(32, 32))
    hnet.add_task()
    t, y = spiral()
    losses = train_task(hnet, target, 0, t, y, steps=150)
    return hnet, target, losses


# (1) sNODE: Lyapunov decrease, V(0) = 0, V > 0 ------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["hn", "chn"])
def test_snode_projection_satisfies_lyapunov_decrease(kind: str) -> None:
    torch.manual_seed(1)
    target = StableNodeField(3, (16, 16), (12, 12, 12), alpha=ALPHA)
    projected = checked = 0
    for seed in range(3):
        torch.manual_seed(seed)
        hnet = tiny_hypernet(kind, target)
        for scheme in INITIALISERS:
            initialise(hnet, scheme)
            task = hnet.add_task()
            generated = hnet.generate(task).detach()
            for theta in (generated, generated + 0.5 * torch.randn_like(generated)):
                params = target.unflatten(theta)
                x = torch.randn(300, 3) * torch.logspace(-2, 1, 300)[:, None]
                t = torch.rand(300) * 3
                f = target(theta, x, t)
                xg = x.clone().requires_grad_(True)
                v = target.lyapunov.value(params, xg)
                (grad_v,) = torch.autograd.grad(v.sum(), xg)
                fhat = target.fhat(params, x, t)
                decrease = (grad_v * f).sum(-1) + ALPHA * v
                scale = grad_v.norm(dim=-1) * fhat.norm(dim=-1) + ALPHA * v
                assert (decrease <= 1e-5 * scale).all(), (decrease / scale).max()
                assert (v > 0).all()
                assert target.lyapunov.value(params, torch.zeros(1, 3)).item() == 0.0
                assert torch.isfinite(f).all()
                holds = ((grad_v * fhat).sum(-1) + ALPHA * v) <= 0
                assert torch.equal(f[holds], fhat[holds])  # projection is the identity where eq. 3.11 holds
                projected += int((~holds).sum())
                checked += x.shape[0]
    assert 0 < projected < checked  # both branches of the projection were exercised


def test_snode_gradients_reach_fhat_and_v() -> None:
    torch.manual_seed(4)
    target = StableNodeField(2, (8,), (6, 6), alpha=ALPHA)
    theta = target.init_flat().requires_grad_(True)
    t, y = spiral(steps=5)
    trajectory_loss(target.trajectory(theta, y[:, 0], t), y).backward()
    grads = target.unflatten(theta.grad)
    assert all(torch.isfinite(g).all() for g in grads.values())
    assert any(g.abs().sum() > 0 for name, g in grads.items() if name.startswith("fhat"))
    assert any(g.abs().sum() > 0 for name, g in grads.items() if name.startswith("V"))


# (2) regulariser eq. 3.2 ----------------------------------------------------------------------------------------


def test_regulariser_keeps_earlier_task_outputs(task0: tuple[HyperNetwork, NodeField, list[float]]) -> None:
    hnet0, target, _ = task0
    earlier = [hnet0.task_embeddings[0]]
    stored = hnet0.snapshot_targets(earlier)
    assert regulariser(hnet0, earlier, stored, beta=5e-3).item() == 0.0  # right at the start of task 1
    t, y = spiral(phase=1.5, radii=(0.5, 1.2))
    drift = {}
    for beta in (5e-3, 0.0):  # Table A.1 beta, and no regulariser
        hnet = copy.deepcopy(hnet0)
        torch.manual_seed(1)
        task = hnet.add_task()
        losses = train_task(
            hnet, target, task, t, y, steps=60, embeddings=[hnet.task_embeddings[0]], targets=stored, beta=beta
        )
        assert losses[-1] < 0.5 * losses[0]  # task 1 is still learned
        with torch.no_grad():
            drift[beta] = ((hnet.generate(0) - stored[0]).norm() / stored[0].norm()).item()
    assert drift[5e-3] < 0.1 * drift[0.0], drift


def test_regulariser_value_matches_eq_3_2() -> None:
    torch.manual_seed(5)
    target = NodeField(2, (4,))
    hnet = HyperNetwork(target.specs, task_emb_dim=3, hidden=(5,))
    embs = [hnet.task_embeddings[hnet.add_task()] for _ in range(3)]
    stored = [torch.zeros(target.num_params) for _ in embs]
    expected = 0.2 / 3 * sum(hnet(e).pow(2).sum() for e in embs)
    torch.testing.assert_close(regulariser(hnet, embs, stored, beta=0.2), expected)
    assert regulariser(hnet, [], [], beta=0.2).item() == 0.0


# (3) shapes and parameter counts -------------------------------------------------------------------------------


@pytest.mark.parametrize("chunk", [1, 7, 56, 57, 58, 1000])  # P = 57
def test_output_sizes_and_chunk_count(chunk: int) -> None:
    target = NodeField(2, (5, 5))
    p = sum(s.numel for s in target.specs)
    assert target.num_params == p == (2 * 5 + 5) + (5 * 5 + 5) + (5 * 2 + 2)
    hn = HyperNetwork(target.specs, task_emb_dim=4, hidden=(6,))
    assert hn.generate(hn.add_task()).shape == (p,)
    chn = ChunkedHyperNetwork(target.specs, task_emb_dim=4, chunk_emb_dim=3, chunk_size=chunk, hidden=(6,))
    assert chn.num_chunks == math.ceil(p / chunk) == chn.chunk_embeddings.shape[0]
    assert chn.generate(chn.add_task()).shape == (p,)
    theta = torch.arange(p, dtype=torch.float32)
    flat = torch.cat([v.reshape(-1) for v in target.unflatten(theta).values()])
    assert torch.equal(flat, theta)  # the layout is a row-major split in spec order


def test_snode_layout_contains_fhat_with_time_and_v() -> None:
    target = StableNodeField(6, (100, 100, 100), (100, 100, 100))
    fhat = (7 * 100 + 100) + 2 * (100 * 100 + 100) + (100 * 6 + 6)
    icnn = (100 * 6 + 100) + 2 * (100 * 6 + 100 + 100 * 100) + (6 + 1 + 100)
    assert target.num_params == fhat + icnn == 43813


@pytest.mark.parametrize(
    ("hypernet", "kind", "params", "phi", "chunks"),
    [
        ("hn", "node", 47256, 14481756, None),
        ("hn", "snode", 43813, 13445413, None),
        ("chn", "node", 2015006, 2863268, 246),
        ("chn", "snode", 2038213, 2864036, 249),
    ],
)
def test_seed_sizes(hypernet: str, kind: str, params: int, phi: int, chunks: int | None) -> None:
    with torch.device("meta"):
        hnet, target = build_networks(preset(hypernet, kind))  # type: ignore[arg-type]
    assert target.num_params == params == hnet.num_outputs
    assert hnet.num_phi() == phi
    if chunks is not None:
        assert isinstance(hnet, ChunkedHyperNetwork) and hnet.num_chunks == chunks


def test_architecture_presets_follow_tables_a2_a3() -> None:
    cfg = architecture_preset("chn", "node", hypernet_layers=8, target_layers=2)
    assert cfg.hypernet.hidden == (265,) * 8 and cfg.target.hidden == (1400, 1400)  # type: ignore[union-attr]
    cfg = architecture_preset("hn", "snode", hypernet_layers=2, target_layers=4)
    assert cfg.hypernet.hidden == (302, 302)
    assert cfg.target.fhat_hidden == (108,) * 4 and cfg.target.v_hidden == (70,) * 3  # type: ignore[union-attr]
    assert preset("hn", "node").train.lr == 5e-5 and preset("chn", "snode").hypernet.chunk_size == 8192


# (4) a NODE fits a trajectory -----------------------------------------------------------------------------------


def test_node_fits_a_short_trajectory(task0: tuple[HyperNetwork, NodeField, list[float]]) -> None:
    losses = task0[2]
    assert losses[-1] < 0.5 * losses[0], (losses[0], losses[-1])


def test_rk4_and_euler_solve_a_linear_ode() -> None:
    t = torch.linspace(0.0, 1.0, 21)
    y0 = torch.tensor([[1.0, -2.0]])
    exact = y0[:, None, :] * torch.exp(-t)[None, :, None]
    rk4 = odeint(lambda _t, y: -y, y0, t, method="rk4")
    euler = odeint(lambda _t, y: -y, y0, t, method="euler")
    assert rk4.shape == (1, 21, 2) and torch.equal(rk4[:, 0], y0)
    assert (rk4 - exact).abs().max() < 1e-6 < (euler - exact).abs().max() < 2e-2


# (5) initialisers -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["kaiming", "xavier"])
def test_kaiming_and_xavier_bounds(scheme: str) -> None:
    torch.manual_seed(6)
    target = NodeField(3, (40, 10))
    hnet = initialise(HyperNetwork(target.specs, task_emb_dim=64, hidden=(128, 128)), scheme)
    for layer in [*hnet.hidden, hnet.output]:
        fan_out, fan_in = layer.weight.shape
        bound = 1 / math.sqrt(fan_in) if scheme == "kaiming" else math.sqrt(6 / (fan_in + fan_out))
        w = layer.weight
        assert w.abs().max() <= bound * (1 + 1e-6)
        assert w.abs().max() > 0.95 * bound
        assert abs(w.var().item() / (bound**2 / 3) - 1) < 0.15
        assert layer.bias.abs().max() <= 1 / math.sqrt(fan_in)


def test_pwi_hyperfan_out_gives_generated_weights_variance_one_over_fan_out() -> None:
    target = NodeField(3, (40, 10))  # generated weights with fan-out 40, 10 and 3
    weights = [s for s in target.specs if not s.is_bias]
    ratios: dict[str, list[float]] = {s.name: [] for s in weights}
    for seed in range(20):
        torch.manual_seed(seed)
        hnet = initialise(HyperNetwork(target.specs, task_emb_dim=16, hidden=(128, 128)), "pwi")
        for layer in hnet.hidden:  # hidden layers: Kaiming fan-in for ReLU, zero bias
            assert layer.weight.abs().max() <= math.sqrt(6 / layer.in_features) and not layer.bias.any()
        assert not hnet.output.bias.any()
        with torch.no_grad():
            for _ in range(3):
                params = target.unflatten(hnet.generate(hnet.add_task()))
                for s in target.specs:
                    if s.is_bias:
                        assert not params[s.name].any()  # weights-only variant: generated biases start at 0
                    else:
                        ratios[s.name].append(params[s.name].pow(2).mean().item() * s.fan_out)
    for name, values in ratios.items():
        mean = sum(values) / len(values)
        assert 0.75 < mean < 1.33, (name, mean)


def test_pwi_chunked_matches_mean_target_variance() -> None:
    target = NodeField(3, (40, 10))
    weights = [s for s in target.specs if not s.is_bias]
    mean_var = sum(s.numel / s.fan_out for s in weights) / sum(s.numel for s in weights)
    ratios = []
    for seed in range(20):
        torch.manual_seed(seed)
        hnet = initialise(ChunkedHyperNetwork(target.specs, 16, 16, 64, hidden=(128, 128)), "pwi")
        with torch.no_grad():
            for _ in range(3):
                params = target.unflatten(hnet.generate(hnet.add_task()))
                flat = torch.cat([params[s.name].reshape(-1) for s in weights])
                ratios.append(flat.pow(2).mean().item() / mean_var)
    assert 0.7 < sum(ratios) / len(ratios) < 1.4


def test_make_optimiser_names_and_lr() -> None:
    p = [torch.nn.Parameter(torch.zeros(2))]
    for name, cls in (("Adam", torch.optim.Adam), ("RMSProp", torch.optim.RMSprop), ("sgd", torch.optim.SGD)):
        opt = make_optimiser(name, p, lr=5e-5)
        assert isinstance(opt, cls) and opt.param_groups[0]["lr"] == 5e-5


# (6) bad settings -----------------------------------------------------------------------------------------------


def test_bad_settings_raise_value_error_naming_the_problem() -> None:
    target = NodeField(2, (4,))
    hnet = HyperNetwork(target.specs, task_emb_dim=3, hidden=(5,))
    hnet.add_task()
    with pytest.raises(ValueError, match="unknown optimiser 'adamw'"):
        make_optimiser("adamw", hnet.phi())
    with pytest.raises(ValueError, match="unknown initialiser 'he'"):
        initialise(hnet, "he")
    with pytest.raises(ValueError, match="'pwi' needs a HyperNetwork"):
        initialise(torch.nn.Linear(2, 2), "pwi")
    with pytest.raises(ValueError, match=f"flat parameter vector of length {target.num_params}, got shape \\(7,\\)"):
        target(torch.zeros(7), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="states of size 2"):
        target(torch.zeros(target.num_params), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="task embeddings of shape \\(E,\\) with E = 3"):
        hnet(torch.zeros(4))
    with pytest.raises(ValueError, match="task id 5 out of range"):
        hnet.generate(5)
    with pytest.raises(ValueError, match="1 earlier embeddings but 0 stored targets"):
        regulariser(hnet, [hnet.task_embeddings[0]], [])
    with pytest.raises(ValueError, match="stored target has shape"):
        regulariser(hnet, [hnet.task_embeddings[0]], [torch.zeros(3)])
    with pytest.raises(ValueError, match="unknown ODE method 'dopri5'"):
        odeint(lambda _t, y: y, torch.zeros(1, 2), torch.linspace(0, 1, 3), method="dopri5")
    with pytest.raises(ValueError, match="unknown activation 'gelu'"):
        NodeField(2, (4,), activation="gelu")
    snode = StableNodeField(2, (4,), (4,))
    with pytest.raises(ValueError, match="takes the time as an input"):
        snode(torch.zeros(snode.num_params), torch.zeros(1, 2))
    with pytest.raises(ValueError, match="prediction shape"):
        trajectory_loss(torch.zeros(1, 3, 2), torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="unknown hypernetwork kind 'mlp'"):
        preset("mlp", "node")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="target_layers=5 is not in Tables A.2/A.3"):
        architecture_preset("hn", "node", target_layers=5)


def test_lyapunov_closed_form_gradient_matches_autograd() -> None:
    """grad V written out equals autograd's, and the loss backpropagates through it into the parameters alike."""
    torch.manual_seed(3)
    target = StableNodeField(3, (16, 16), (12, 12, 12), alpha=ALPHA)
    theta = (torch.randn(target.num_params, dtype=torch.float64) * 0.5).requires_grad_(True)
    params = target.unflatten(theta)
    x = torch.randn(200, 3, dtype=torch.float64) * torch.logspace(-2, 1, 200, dtype=torch.float64)[:, None]
    x.requires_grad_(True)
    v, grad_v = target.lyapunov.value_and_grad(params, x)
    v_ref = target.lyapunov.value(params, x)
    (grad_ref,) = torch.autograd.grad(v_ref.sum(), x, create_graph=True)
    torch.testing.assert_close(v, v_ref)
    torch.testing.assert_close(grad_v, grad_ref)
    weights = torch.randn(200, 3, dtype=torch.float64)
    (d_theta,) = torch.autograd.grad((grad_v * weights).sum(), theta)
    (d_theta_ref,) = torch.autograd.grad((grad_ref * weights).sum(), theta)
    torch.testing.assert_close(d_theta, d_theta_ref)
