"""Actors with ``--obs pixels --encoder PATH``: the frozen encoder runs on every frame (charged as
the ``encoder`` component), latents travel over real Zenoh, and the learner trains on them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from modec.acting.rollout import Rollout
from modec.emulation.devices import get_profile
from modec.encoders import EncoderConfig, make_model
from modec.encoders.checkpoint import save_checkpoint
from modec.encoders.frozen import EncodedEnv, FrozenEncoder, check_encoder
from modec.envs import MultiTaskEnv
from modec.errors import ConfigError
from modec.policies import EnvSpec, get_builder
from modec.topology import ModularNetConfig

MODEC = [sys.executable, "-m", "services.cli"]
SIZE, LATENT = 16, 8


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An (untrained) autoencoder written as ``modec encoders train`` writes one."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("encoder") / "vae.safetensors"
    model = make_model("vae", EncoderConfig(image_size=SIZE, latent_size=LATENT))
    save_checkpoint(path, model, {"epochs": 0})
    return path


def test_the_policy_sees_the_latent_and_the_decision_pays_the_encoding(checkpoint: Path) -> None:
    env = EncodedEnv(
        MultiTaskEnv(("reach-v3", "button-press-v3"), [1], seed=0, obs="pixels", image_size=SIZE),
        FrozenEncoder(checkpoint),
    )
    spec = EnvSpec.of_env(env)
    assert (spec.obs_dim, spec.latent_size, spec.n_tasks, spec.obs_dtype) == (LATENT + 2, LATENT, 2, "float32")
    policy = get_builder("static").make_policy(spec, ModularNetConfig(image_size=SIZE), "orin", 0)
    device = get_profile("orin")
    rollout = Rollout(env, policy, device, seed=0)
    obs = rollout.obs
    assert obs.shape == (LATENT + 2,) and obs.dtype == np.float32 and obs[LATENT:].tolist() == [0.0, 1.0]
    record = rollout.step(constraint_ms=1e6, policy_version=0)
    nominal = env.encoder.nominal_ms(device)
    assert 0 < nominal < 2  # four small convs and three fc layers on Orin
    assert record.latency.encoder_ms == pytest.approx(nominal, rel=0.5)  # jitter around it
    assert record.latency.total_ms > record.latency.base_ms  # the encoding counts against the constraint
    tight = rollout.step(constraint_ms=record.latency.base_ms, policy_version=0)  # enough for the policy alone
    assert tight.deadline_miss
    env.close()


def test_an_encoder_that_does_not_fit_the_run_stops_the_start(checkpoint: Path) -> None:
    with pytest.raises(ConfigError, match="--obs pixels"):
        check_encoder(checkpoint, "state", SIZE)
    with pytest.raises(ConfigError, match=f"--net.image-size {SIZE}"):
        check_encoder(checkpoint, "pixels", 64)


def test_compare_trains_on_latents_over_zenoh_and_tabulates_the_curves(checkpoint: Path, tmp_path: Path) -> None:
    """``modec encoders compare`` runs ``modec up`` (real processes, real Zenoh) with the encoder on
    the actor, two seeds at once (``--jobs 2``), then reads the runs' evaluation curves into the
    table and the plot."""
    out = tmp_path / "compare"
    tiny = ["--sac-preset", "tiny", "--actor.transition-batch", "20", "--imitation.learning-starts", "20"]
    result = subprocess.run(
        [*MODEC, "encoders", "compare", "--encoders", str(checkpoint.parent), "--no-raw", "--seeds", "2", "--jobs", "2",
         "--constraint", "fixed:100", "--steps", "120", "--eval-every", "60", "--eval-episodes", "1",
         "--max-episode-steps", "30", "--up-args", json.dumps(tiny), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = json.loads((out / "runs" / "vae-s0" / "summary.json").read_text())
    (actor,) = summary["actors"]
    assert summary["status"] == "finished" and summary["transitions_lost"] == 0
    assert actor["obs"] == "latent" and actor["obs_dim"] == LATENT + 1
    assert actor["latency_mean_ms"]["encoder"] > 0
    assert summary["learner"]["transitions_received"] == 120 and summary["learner"]["updates"] > 0
    # a latent transition is a fraction of a pixel one (3 x 16 x 16 bytes of frame, twice, before)
    assert actor["bytes_per_transition"] < 3 * SIZE * SIZE
    table = json.loads((out / "compare.json").read_text())["table"]
    budget = json.loads((out / "runs" / "vae-s0" / "settings.json").read_text())["processes"]["budget"]
    assert budget["budget_presets"] == {"orin": "fixed:100", "evaluator": "fixed:100"}  # --constraint reached both
    assert actor["deadline_miss_rate"] == 0
    other = json.loads((out / "runs" / "vae-s1" / "summary.json").read_text())
    assert other["status"] == "finished" and other["learner"]["transitions_received"] == 120
    both = [*summary["learner"]["eval"]["curve"], *other["learner"]["eval"]["curve"]]
    nominal = sorted({60 * (p["env_steps"] // 60) for p in both})
    assert list(table) == ["vae"] and table["vae"]["env_steps"] == nominal and nominal
    assert nominal[-1] == 120 and table["vae"]["final_env_steps"] == 120  # up waits for the last evaluation
    assert summary["learner"]["replay_ratio"]["achieved"] > 0 and actor["offline_steps_taken"] == 0
    encoder_ms = [s["actors"][0]["latency_mean_ms"]["encoder"] for s in (summary, other)]
    assert table["vae"]["encoder_ms"] == pytest.approx(sum(encoder_ms) / 2)
    assert "| vae | 2 |" in (out / "compare.md").read_text() and (out / "compare.png").stat().st_size > 0
