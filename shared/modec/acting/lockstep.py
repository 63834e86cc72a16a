"""Many episodes in lockstep: every lane's step decided by one batched policy call (evaluation).

An evaluation runs thousands of short, independent episodes. One at a time, an actor pays the
policy's batch-1 overhead on every step (torch dispatch of its small layers: most of an
evaluation step here). :class:`LockstepRollout` runs several envs side by side, one *lane* each,
and decides the step of every lane whose episode is running with one
:func:`~modec.policies.base.act_batch` call; each lane keeps everything a :class:`Rollout` keeps
per episode (its previous action for the deadline rule, its own latency-jitter stream, its return
and success), so a lane's episode is the episode a ``Rollout`` would run with the same
constraints and jitter draws. The device's latency is charged per lane from that lane's own
trace; on a ``measured`` device (``host``, which charges the wall time of what ran) the lanes are
decided one at a time, so the wall time stays one decision's.

A lane runs ``episodes`` episodes and then stops; the rollout is done when every lane is.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from modec.acting.rollout import charge_decision
from modec.emulation.devices import DeviceProfile, LatencyBreakdown, apply_deadline
from modec.encoders.frozen import EncodedEnv
from modec.envs import Goal, MultiTaskEnv
from modec.policies import ActingPolicy
from modec.policies.base import act_batch


@dataclass(frozen=True)
class LaneStep:
    """What one lane's step did (an evaluation reads no more of a transition than this)."""

    lane: int
    constraint_ms: float
    latency: LatencyBreakdown
    deadline_miss: bool
    executed_fraction: float
    done: bool  # the step ended the lane's episode (terminated or truncated)
    success: bool  # of the episode, when ``done``: a success at any of its steps
    episode_return: float  # of the episode, when ``done``
    episode_steps: int  # steps of the episode so far
    goal: Goal  # the episode's goal
    episode: int  # index of the episode within the lane


class _Lane:
    def __init__(self, env: MultiTaskEnv | EncodedEnv, episodes: int, rng: np.random.Generator) -> None:
        self.env, self.episodes, self.rng = env, episodes, rng
        self.finished = 0
        self.obs = env.reset()
        self.goal = env.goal
        self.previous_action = np.zeros(env.action_dim, dtype=np.float32)
        self.episode_return, self.episode_success, self.steps = 0.0, False, 0
        self.started = True

    @property
    def active(self) -> bool:
        return self.finished < self.episodes


class LockstepRollout:
    """Steps ``envs`` side by side with ``policy`` on ``device``; lane ``i`` runs ``episodes[i]``
    episodes of ``envs[i]`` (every env already built, or building itself on its first reset).

    ``seed`` seeds each lane's latency-jitter stream (``[seed, 0x1A7, lane]``), so a lane's
    charges do not depend on how many other lanes run or when they finish.
    """

    def __init__(
        self,
        envs: Sequence[MultiTaskEnv | EncodedEnv],
        policy: ActingPolicy,
        device: DeviceProfile,
        episodes: Sequence[int],
        seed: int,
        deterministic: bool = True,
    ) -> None:
        if len(envs) != len(episodes) or not envs:
            raise ValueError(f"one episode count per env: {len(envs)} envs, {len(episodes)} counts")
        if any(n < 1 for n in episodes):
            raise ValueError(f"every lane runs at least one episode, got {list(episodes)}")
        self.policy, self.device, self.deterministic = policy, device, deterministic
        self.lanes = [
            _Lane(env, n, np.random.default_rng([seed, 0x1A7, i]))
            for i, (env, n) in enumerate(zip(envs, episodes, strict=True))
        ]

    @property
    def active(self) -> list[int]:
        """Lanes whose episodes are not all run, in lane order."""
        return [i for i, lane in enumerate(self.lanes) if lane.active]

    def episode_started(self, lane: int) -> bool:
        """Whether lane ``lane``'s next step is the first of an episode (a per-episode constraint
        is drawn then)."""
        return self.lanes[lane].started

    def step(self, lanes: Sequence[int], constraints_ms: Sequence[float]) -> list[LaneStep]:
        """One step of each of ``lanes`` (active ones) under its constraint, decided together."""
        if len(lanes) != len(constraints_ms):
            raise ValueError(f"one constraint per lane: {len(lanes)} lanes, {len(constraints_ms)} constraints")
        running = [self.lanes[i] for i in lanes]
        if not all(lane.active for lane in running):
            raise ValueError(f"lanes {[i for i in lanes if not self.lanes[i].active]} have run all their episodes")
        obs = np.stack([lane.obs for lane in running])
        constraints = np.asarray(constraints_ms, dtype=np.float64)
        if self.device.measured:  # its charge is the wall time of what ran: one decision at a time
            decisions = [
                self.policy.act(o, float(c), deterministic=self.deterministic)
                for o, c in zip(obs, constraints, strict=True)
            ]
        else:
            decisions = act_batch(self.policy, obs, constraints, deterministic=self.deterministic)
        out = []
        for index, lane, decision, constraint in zip(lanes, running, decisions, constraints, strict=True):
            latency = charge_decision(self.device, decision.trace, lane.env, lane.rng)
            action, missed = apply_deadline(decision.action, lane.previous_action, latency.total_ms, float(constraint))
            result = lane.env.step(action)
            lane.started = False
            lane.steps += 1
            lane.episode_return += result.reward
            lane.episode_success = lane.episode_success or result.success
            lane.previous_action = np.asarray(action, dtype=np.float32)
            done = result.terminated or result.truncated
            out.append(
                LaneStep(
                    lane=index,
                    constraint_ms=float(constraint),
                    latency=latency,
                    deadline_miss=missed,
                    executed_fraction=decision.trace.executed_fraction,
                    done=done,
                    success=lane.episode_success,
                    episode_return=lane.episode_return,
                    episode_steps=lane.steps,
                    goal=lane.goal,
                    episode=lane.finished,
                )
            )
            if done:
                lane.finished += 1
                lane.episode_return, lane.episode_success, lane.steps = 0.0, False, 0
                lane.previous_action = np.zeros(lane.env.action_dim, dtype=np.float32)
                lane.started = True
                if lane.active:
                    lane.obs = lane.env.reset()
                    lane.goal = lane.env.goal
            else:
                lane.obs = result.next_obs
        return out


__all__ = ["LaneStep", "LockstepRollout"]
