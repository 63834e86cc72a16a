"""One actor's decision and environment step, with the latency charge and the deadline rule.

``Rollout.step`` is everything an actor does per step except talking to the network: decide with
the policy under the step's constraint, charge the device's latency, apply the deadline rule, step
the environment and return the transition. It is pure enough to test without processes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from modec.emulation.devices import DeviceProfile, ExecutionTrace, LatencyBreakdown, apply_deadline
from modec.envs import MultiTaskEnv  # or an EncodedEnv (modec.encoders.frozen), which charges its encoding
from modec.policies import ActingPolicy
from modec.policies.base import ExecutedColumns


@dataclass(frozen=True)
class StepRecord:
    """One transition plus how the decision went."""

    env_step: int
    task_id: int
    obs: np.ndarray
    action: np.ndarray  # what the environment received (held previous action on a miss)
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
    success: bool
    constraint_ms: float
    latency: LatencyBreakdown
    deadline_miss: bool
    executed_fraction: float
    policy_version: int
    executed: ExecutedColumns  # the policy's own columns: what it executed (mask, width, depth)
    expert_action: np.ndarray | None = None  # the scripted expert's action for obs (None: not asked for)
    expert_acted: bool = False  # the expert's action was executed instead of the policy's


@dataclass
class EpisodeStats:
    episodes: int = 0
    successes: int = 0
    last_return: float = 0.0
    last_success: bool = False

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0


class Rollout:
    """Steps ``env`` with ``policy`` on ``device``; the previous action starts at zero each episode.

    ``experts``: each step also asks the environment's scripted expert for its action on the
    observation the policy decided on (off the device's clock: it is a label, not part of the
    decision). ``expert_share`` (DAgger's beta, settable between steps) is the probability that a
    step executes the expert's action instead of the policy's; the policy still decides, is
    charged and judged by the deadline rule (a miss holds the previous action, whoever proposed).
    """

    def __init__(
        self,
        env: MultiTaskEnv,
        policy: ActingPolicy,
        device: DeviceProfile,
        seed: int,
        deterministic: bool = False,
        experts: bool = False,
    ) -> None:
        self.env, self.policy, self.device = env, policy, device
        self.deterministic = deterministic  # evaluation: the mean action, no exploration
        self.experts = experts
        self.expert_share = 0.0
        self.mean_action = False  # DAgger: act with the mean action (the choices still explore)
        self.rng = np.random.default_rng([seed, 0x1A7])  # latency jitter stream
        self.expert_rng = np.random.default_rng([seed, 0xE7])  # which steps the expert acts (its own stream)
        self.env_step = 0
        self.stats = EpisodeStats()
        self.episode_return = 0.0
        self.episode_success = False
        self.obs = env.reset()
        self.previous_action = np.zeros(env.action_dim, dtype=np.float32)
        self.episode_started = True

    def step(self, constraint_ms: float, policy_version: int) -> StepRecord:
        self.episode_started = False
        decision = self.policy.act(
            self.obs, constraint_ms, deterministic=self.deterministic, mean_action=self.mean_action
        )
        latency = charge_decision(self.device, decision.trace, self.env, self.rng)
        expert = np.asarray(self.env.expert_action(self.obs), dtype=np.float32) if self.experts else None
        expert_acted = expert is not None and self.expert_share > 0 and self.expert_rng.random() < self.expert_share
        proposed = expert if expert is not None and expert_acted else decision.action
        action, missed = apply_deadline(proposed, self.previous_action, latency.total_ms, constraint_ms)
        task_id = self.env.task_id
        result = self.env.step(action)
        record = StepRecord(
            env_step=self.env_step,
            task_id=task_id,
            obs=self.obs,
            action=np.asarray(action, dtype=np.float32),
            reward=result.reward,
            next_obs=result.next_obs,
            terminated=result.terminated,
            truncated=result.truncated,
            success=result.success,
            constraint_ms=constraint_ms,
            latency=latency,
            deadline_miss=missed,
            executed_fraction=decision.trace.executed_fraction,
            policy_version=policy_version,
            executed=decision.executed,
            expert_action=expert,
            expert_acted=bool(expert_acted),
        )
        self.env_step += 1
        self.episode_return += result.reward
        self.episode_success = self.episode_success or result.success
        self.previous_action = record.action
        if result.terminated or result.truncated:
            self._end_episode()
        else:
            self.obs = result.next_obs
        return record

    def _end_episode(self) -> None:
        self.stats.episodes += 1
        self.stats.successes += int(self.episode_success)
        self.stats.last_return = self.episode_return
        self.stats.last_success = self.episode_success
        self.episode_return, self.episode_success = 0.0, False
        self.obs = self.env.reset()
        self.previous_action = np.zeros(self.env.action_dim, dtype=np.float32)
        self.episode_started = True


def charge_decision(
    device: DeviceProfile, trace: ExecutionTrace, env: object, rng: np.random.Generator
) -> LatencyBreakdown:
    """The device's latency for a decision on ``env``'s observation: the policy's ``trace``, plus
    the frozen encoder's that made the observation (``--encoder``: the env has an ``encoding_trace``)."""
    latency = device.charge(trace, rng)
    encoding = getattr(env, "encoding_trace", None)
    return latency if encoding is None else device.charge(encoding, rng) + latency


UNLIMITED_MS = math.inf  # no deadline: every policy runs its full network


def full_latency_ms(policy: ActingPolicy, device: DeviceProfile, obs: np.ndarray, rng: np.random.Generator) -> float:
    """The device's latency for the full network: nominal for a model, median of 30 runs on host."""
    if not device.measured:
        trace = policy.act(obs, UNLIMITED_MS).trace
        return device.nominal_ms(trace.units, trace.catalog)
    runs = [device.charge(policy.act(obs, UNLIMITED_MS).trace, rng).total_ms for _ in range(30)]
    return float(np.median(runs))
