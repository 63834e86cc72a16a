"""An actor's frozen encoder (``--obs pixels --encoder PATH``): frames in, latents out.

:class:`EncodedEnv` wraps the actor's pixel :class:`modec.envs.MultiTaskEnv`: every observation
(the uint8 frame and the task one-hot) is replaced by the float32 latent of the frozen encoder
followed by the same one-hot, so the policy, the wire and the learner's replay see a small state
(64 + n_tasks floats against 3 x S x S + n_tasks bytes). The encoding of the observation a
decision reads is part of that decision: ``encoding_trace`` is charged by the device profile as
the ``encoder`` latency component (its units priced from the encoder's shape, or on ``host`` the
measured wall time), and counts against the step's constraint like the policy's own components.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from modec.emulation.costs import catalog
from modec.emulation.devices import DeviceProfile, ExecutionTrace
from modec.encoders.checkpoint import load_checkpoint, read_metadata
from modec.encoders.costs import ENCODER_UNIT, encoder_unit
from modec.envs import MultiTaskEnv, StepResult
from modec.errors import ConfigError


def check_encoder(path: Path, obs: str, image_size: int) -> dict[str, Any]:
    """The checkpoint's metadata if it fits a run observing ``obs`` at ``image_size`` px;
    ConfigError saying what to change otherwise."""
    if obs != "pixels":
        raise ConfigError(f"encoder {path} encodes frames: run it with --obs pixels (obs is {obs!r})")
    meta = read_metadata(path)
    if meta["image_size"] != image_size:
        raise ConfigError(
            f"encoder {path} takes {meta['image_size']} px frames but the actors render {image_size} px: "
            f"set --net.image-size {meta['image_size']}"
        )
    return meta


class FrozenEncoder:
    """A trained encoder, evaluated one frame at a time without gradients."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.model, meta = load_checkpoint(self.path)
        self.name, self.latent_size, self.image_size = meta["name"], meta["latent_size"], meta["image_size"]
        self.units = catalog([encoder_unit(self.model, self.image_size)])

    @torch.no_grad()
    def encode(self, frame: np.ndarray) -> tuple[np.ndarray, float]:
        """uint8 (3, S, S) -> float32 (latent_size,), and the wall time it took in ms."""
        started = time.perf_counter()
        x = torch.from_numpy(frame.reshape(1, 3, self.image_size, self.image_size)).float().div_(255.0)
        latent = self.model.encode(x)[0].numpy().astype(np.float32)
        return latent, (time.perf_counter() - started) * 1e3

    def trace(self, wall_ms: float) -> ExecutionTrace:
        return ExecutionTrace(units={"encoder": {ENCODER_UNIT: 1}}, wall_ms={"encoder": wall_ms}, catalog=self.units)

    def nominal_ms(self, device: DeviceProfile) -> float:
        """Noise-free cost of one encoding on ``device`` (its measured median on ``host``)."""
        if not device.measured:
            return device.nominal_ms({"encoder": {ENCODER_UNIT: 1}}, self.units)
        blank = np.zeros((3, self.image_size, self.image_size), dtype=np.uint8)
        return float(np.median([self.encode(blank)[1] for _ in range(20)]))


class EncodedEnv:
    """A pixel env whose observations are the frozen encoder's latent and the task one-hot."""

    def __init__(self, env: MultiTaskEnv, encoder: FrozenEncoder) -> None:
        if not env.pixels or env.image_size != encoder.image_size:
            raise ConfigError(
                f"encoder {encoder.path} takes {encoder.image_size} px frames; the env renders "
                f"{env.image_size if env.pixels else 'no'} px frames "
                f"(--obs pixels --net.image-size {encoder.image_size})"
            )
        self.env, self.encoder = env, encoder
        self.pixels_dim = 3 * env.image_size**2
        self.obs_dim = encoder.latent_size + env.n_tasks_total
        self.latent_size = encoder.latent_size
        self.encoding_trace: ExecutionTrace | None = None  # of the observation returned last

    def __getattr__(self, name: str) -> Any:  # task_id, task_name, action_dim, build_all, close, ...
        return getattr(self.env, name)

    @property
    def pixels(self) -> bool:
        return False  # what the policy sees

    def _encode(self, obs: np.ndarray) -> np.ndarray:
        latent, wall_ms = self.encoder.encode(obs[: self.pixels_dim])
        self.encoding_trace = self.encoder.trace(wall_ms)
        return np.concatenate([latent, obs[self.pixels_dim :].astype(np.float32)])

    def reset(self) -> np.ndarray:
        return self._encode(self.env.reset())

    def step(self, action: np.ndarray) -> StepResult:
        result = self.env.step(action)
        return StepResult(
            next_obs=self._encode(result.next_obs),
            reward=result.reward,
            terminated=result.terminated,
            truncated=result.truncated,
            success=result.success,
        )

    def expert_action(self, obs: np.ndarray) -> np.ndarray:
        """The scripted expert reads the simulator's state (the pixel env keeps it), not ``obs``."""
        return self.env.expert_action(np.zeros(self.env.obs_dim, dtype=np.uint8))

    def __enter__(self) -> EncodedEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.env.close()


@functools.cache
def frozen_encoder(path: Path) -> FrozenEncoder:
    """One loaded encoder per checkpoint and process (an evaluator builds envs again and again)."""
    return FrozenEncoder(path)


def observation_env(env: MultiTaskEnv, encoder: Path | None) -> MultiTaskEnv | EncodedEnv:
    """``env`` as the policy observes it: itself, or through the frozen encoder at ``encoder``."""
    return env if encoder is None else EncodedEnv(env, frozen_encoder(Path(encoder).resolve()))


def encoding_ms(env: MultiTaskEnv | EncodedEnv, device: DeviceProfile) -> float:
    """What encoding one frame adds to a decision on ``device``: 0 without an encoder."""
    return env.encoder.nominal_ms(device) if isinstance(env, EncodedEnv) else 0.0
