import math

import pytest
import torch
from conftest import TinyActor
from pydantic import ValidationError
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from modec.errors import ConfigError
from modec.learning.checkpoint import flatten_state, load_checkpoint, save_checkpoint, unflatten_state
from modec.sac.config import PRESETS, SACConfig
from modec.sac.learning import SAC, TwinCritic, sample_action
from services.bench.sac import measure_updates_per_s, random_minibatch

OBS_DIM, ACTION_DIM = 5, 2


@pytest.fixture(autouse=True)
def one_torch_thread():
    # Tiny networks gain nothing from a second thread, and with two threads OpenMP's spin-waits
    # slow updates tens of times over whenever another process holds one of the two cores.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_sac(config: SACConfig, seed: int = 0, obs_dim: int = OBS_DIM, action_dim: int = 2):
    torch.manual_seed(seed)  # the actor's init; SAC seeds its own generator
    return SAC(TinyActor(obs_dim, action_dim), obs_dim, action_dim, config, seed=seed)


def minibatches(n: int, batch_size: int = 32, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    generator = torch.Generator().manual_seed(seed)
    return [random_minibatch(batch_size, OBS_DIM, ACTION_DIM, generator) for _ in range(n)]


# --- config -------------------------------------------------------------------------------------


def test_presets_have_the_stated_values():
    paper, small, tiny = (SACConfig.preset(name) for name in ("paper", "small", "tiny"))
    assert (paper.actor_lr, paper.critic_lr, paper.batch_size) == (1e-4, 1e-4, 60)
    assert (paper.buffer_size, paper.critic_hidden) == (100_000, (256, 256))
    assert paper.replay_ratio == pytest.approx(1 / 12)
    assert (small.batch_size, small.actor_lr, small.buffer_size) == (128, 3e-4, 100_000)
    assert (small.replay_ratio, small.learning_starts) == (0.25, 1000)
    assert (tiny.batch_size, tiny.buffer_size, tiny.learning_starts) == (32, 5000, 64)
    assert (tiny.replay_ratio, tiny.critic_hidden, tiny.weights_every) == (0.5, (64, 64), 10)
    assert all(config.gamma == 0.99 and config.tau == 0.005 for config in PRESETS.values())
    assert all(field.description for field in SACConfig.model_fields.values())


def test_unknown_preset_lists_the_names():
    with pytest.raises(ConfigError, match="paper.*small.*tiny"):
        SACConfig.preset("huge")


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"tau": 0.0}, "tau"),
        ({"tau": 1.5}, "tau"),
        ({"gamma": 1.0}, "gamma"),
        ({"actor_lr": -1e-3}, "actor_lr"),
        ({"replay_ratio": 0.0}, "replay_ratio"),
        ({"batch_size": 6000}, "buffer_size"),
        ({"critic_hidden": ()}, "critic_hidden"),
        ({"weights_every": 0}, "weights_every"),
        ({"checkpoint_every": -1}, "checkpoint_every"),
    ],
)
def test_bad_values_raise_config_error_naming_the_field(changes, field):
    with pytest.raises(ConfigError, match=field):
        SACConfig.preset("tiny").replace(**changes)


def test_config_is_frozen_and_target_entropy_defaults_to_minus_action_dim():
    config = SACConfig.preset("tiny")
    with pytest.raises(ValidationError):
        config.tau = 0.1
    assert config.entropy_target(4) == -4.0
    assert config.replace(target_entropy=-1.5).entropy_target(4) == -1.5


# --- sample_action ------------------------------------------------------------------------------


def test_log_prob_matches_the_tanh_transformed_gaussian():
    mean = torch.tensor([[0.3, -1.0, 2.0]], dtype=torch.float64).expand(10_000, 3)
    log_std = torch.tensor([[-0.5, 0.2, -1.0]], dtype=torch.float64).expand(10_000, 3)
    action, log_prob = sample_action(mean, log_std, torch.Generator().manual_seed(0))
    assert action.shape == (10_000, 3)
    assert log_prob.shape == (10_000,)
    assert (action.abs() < 1).all()
    reference = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
    torch.testing.assert_close(log_prob, reference.log_prob(action).sum(-1), rtol=1e-6, atol=1e-6)


def test_samples_follow_the_density_the_log_prob_describes():
    n, mu, sigma = 200_000, 0.3, 0.8
    mean = torch.full((n, 1), mu, dtype=torch.float64)
    log_std = torch.full((n, 1), math.log(sigma), dtype=torch.float64)
    action, _ = sample_action(mean, log_std, torch.Generator().manual_seed(1))
    edges = torch.linspace(-1, 1, 21, dtype=torch.float64)
    counts = torch.histc(action, bins=20, min=-1, max=1) / n
    cdf = Normal(mu, sigma).cdf(torch.atanh(edges.clamp(-1 + 1e-12, 1 - 1e-12)))
    torch.testing.assert_close(counts, cdf[1:] - cdf[:-1], atol=4e-3, rtol=0)


def test_log_prob_stays_finite_when_tanh_saturates():
    mean = torch.tensor([[30.0, -30.0]])
    _, log_prob = sample_action(mean, torch.full_like(mean, -5.0))
    assert torch.isfinite(log_prob).all()


# --- twin critic --------------------------------------------------------------------------------


def test_twin_critic_is_two_independent_mlps_in_one_forward():
    critic = TwinCritic(OBS_DIM, ACTION_DIM, (16, 8), torch.Generator().manual_seed(0))
    obs, action = torch.randn(7, OBS_DIM), torch.randn(7, ACTION_DIM)
    q = critic(obs, action)
    assert q.shape == (2, 7)
    for k in range(2):
        x = torch.cat([obs, action], dim=-1)
        for i, (weight, bias) in enumerate(zip(critic.weights, critic.biases, strict=True)):
            x = x @ weight[k] + bias[k]
            x = torch.relu(x) if i < len(critic.weights) - 1 else x
        torch.testing.assert_close(q[k], x.squeeze(-1))
    assert not torch.allclose(q[0], q[1])


# --- SAC update ---------------------------------------------------------------------------------


def test_update_reports_finite_stats():
    sac = make_sac(SACConfig.preset("tiny"))
    stats = sac.update(minibatches(1)[0])
    assert set(stats) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    assert all(isinstance(v, float) and math.isfinite(v) for v in stats.values())
    assert stats["alpha"] == pytest.approx(1.0)  # init_alpha, the value this update used
    assert sac.num_updates == 1


def test_update_rejects_column_shaped_rewards():
    minibatch = minibatches(1)[0]
    minibatch["reward"] = minibatch["reward"][:, None]
    with pytest.raises(ValueError, match="reward"):
        make_sac(SACConfig.preset("tiny")).update(minibatch)


def test_critic_loss_falls_on_a_fixed_regression():
    # All terminal: the target is the reward alone, so the critic faces a fixed regression.
    minibatch = minibatches(1, batch_size=64)[0]
    minibatch["reward"] = torch.sin(minibatch["obs"].sum(-1)) + minibatch["action"][:, 0]
    minibatch["terminated"] = torch.ones(64, dtype=torch.bool)
    sac = make_sac(SACConfig.preset("tiny"))
    losses = [sac.update(minibatch)["critic_loss"] for _ in range(300)]
    assert losses[-1] < 0.1 * losses[0]


def test_only_terminated_cuts_bootstrapping():
    base = minibatches(1)[0]
    other_next = dict(base, next_obs=base["next_obs"] + 3.0)
    for terminated, same in ((True, True), (False, False)):
        a, b = make_sac(SACConfig.preset("tiny")), make_sac(SACConfig.preset("tiny"))
        flags = torch.full((32,), terminated)
        loss_a = a.update(dict(base, terminated=flags))["critic_loss"]
        loss_b = b.update(dict(other_next, terminated=flags))["critic_loss"]
        assert (loss_a == loss_b) is same


def test_target_critic_moves_by_tau():
    sac = make_sac(SACConfig.preset("tiny").replace(tau=0.25))
    for online, target in zip(sac.critic.parameters(), sac.critic_target.parameters(), strict=True):
        assert torch.equal(online, target)
        assert not target.requires_grad
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    sac.update(minibatches(1)[0])
    after = list(sac.critic_target.parameters())
    for old, new, online in zip(before, after, sac.critic.parameters(), strict=True):
        torch.testing.assert_close(new, old + 0.25 * (online.detach() - old))
        assert not torch.equal(new, old)


@pytest.mark.parametrize(("target_entropy", "direction"), [(-20.0, -1), (20.0, +1)])
def test_alpha_moves_towards_the_target_entropy(target_entropy, direction):
    # Entropy of the initial policy is about 1.4 per dim: far above -20, far below +20.
    sac = make_sac(SACConfig.preset("tiny").replace(target_entropy=target_entropy))
    alphas = [sac.update(minibatch)["alpha"] for minibatch in minibatches(20)]
    steps = [b - a for a, b in zip(alphas, alphas[1:], strict=False)]
    assert all(direction * step > 0 for step in steps)
    assert direction * (sac.alpha - 1.0) > 0.01


def test_learns_a_one_step_bandit():
    # Constant obs, one action dim, reward -|a - 0.5|, every step terminal: the best action is 0.5.
    generator = torch.Generator().manual_seed(0)
    n, obs_dim = 4096, 3
    action = torch.rand(n, 1, generator=generator) * 2 - 1
    data = {
        "obs": torch.ones(n, obs_dim),
        "action": action,
        "reward": -(action[:, 0] - 0.5).abs(),
        "next_obs": torch.ones(n, obs_dim),
        "terminated": torch.ones(n, dtype=torch.bool),
    }
    config = SACConfig.preset("tiny").replace(batch_size=64, init_alpha=0.1)
    sac = make_sac(config, obs_dim=obs_dim, action_dim=1)

    def greedy_action() -> float:
        with torch.no_grad():
            return torch.tanh(sac.actor(torch.ones(1, obs_dim))[0]).item()

    start = greedy_action()
    assert abs(start - 0.5) > 0.3
    for _ in range(600):
        rows = torch.randint(0, n, (64,), generator=generator)
        sac.update({key: value[rows] for key, value in data.items()})
    assert abs(greedy_action() - 0.5) < 0.05


def test_checkpoint_round_trip_restores_sac_exactly(tmp_path):
    config = SACConfig.preset("tiny")
    data = minibatches(8)
    sac = make_sac(config, seed=1)
    for minibatch in data[:5]:
        sac.update(minibatch)
    save_checkpoint(tmp_path, *flatten_state(sac.state_dict()))

    restored = make_sac(config, seed=2)  # different init and noise, all overwritten by the load
    loaded = load_checkpoint(tmp_path)
    assert loaded is not None
    restored.load_state_dict(unflatten_state(*loaded))
    assert restored.num_updates == 5
    for minibatch in data[5:]:
        assert restored.update(minibatch) == sac.update(minibatch)
    expected, got = flatten_state(sac.state_dict())[0], flatten_state(restored.state_dict())[0]
    assert expected.keys() == got.keys()
    for name in expected:
        assert torch.equal(expected[name], got[name]), name


# --- bench --------------------------------------------------------------------------------------


def test_measure_updates_per_s_times_real_updates():
    result = measure_updates_per_s(
        config=SACConfig.preset("tiny"),
        actor_factory=TinyActor,
        obs_dim=OBS_DIM,
        action_dim=ACTION_DIM,
        seconds=0.2,
        warmup_updates=2,
    )
    assert result["batch_size"] == 32
    assert result["updates_per_s"] > 0
    assert result["ms_per_update"] == pytest.approx(1000 / result["updates_per_s"])
