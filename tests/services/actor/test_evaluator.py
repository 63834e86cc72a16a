"""The in-training evaluator: every evaluation runs the same episodes (every task, the same goals)."""

from __future__ import annotations

from modec.policies import EnvSpec, get_builder
from modec.reporting.telemetry import RecordingTelemetry
from modec.sac.config import SACConfig
from modec.wire.models import EvalRequest
from modec.wire.weights import policy_state_bytes
from services.actor.evaluator import EvaluatorService, EvaluatorSettings


def test_each_evaluation_runs_every_task_on_the_same_goals(zenoh_mesh) -> None:
    (transport,) = zenoh_mesh(1)
    settings = EvaluatorSettings(
        run_id="evaluator-test",
        actor_id="evaluator",
        device="orin",
        tasks="reach-v3,button-press-v3,door-open-v3",
        max_episode_steps=30,
        rerun=False,
        flow_control=False,
        net={"hidden": 32},
    )
    evaluator = EvaluatorService(settings, transport, RecordingTelemetry())
    tensors = policy_state_bytes(evaluator.policy.network)
    reports = [
        evaluator._evaluate(EvalRequest(learner_started_at=1.0, version=v, env_steps=100 * v, tensors=tensors))
        for v in (1, 2)
    ]
    assert [r.episodes for r in reports] == [3, 3]  # no --eval.episodes: one per task
    # the same weights on the same episodes: the same result (a continuing env would give new goals)
    assert reports[0].mean_return == reports[1].mean_return
    assert reports[0].success_rate == reports[1].success_rate


def test_the_evaluator_of_a_pixel_run_sees_frames(zenoh_mesh) -> None:
    (transport,) = zenoh_mesh(1)
    settings = EvaluatorSettings(
        run_id="evaluator-pixels",
        actor_id="evaluator",
        device="orin",
        tasks="reach-v3",
        obs="pixels",
        max_episode_steps=3,
        rerun=False,
        flow_control=False,
    )
    evaluator = EvaluatorService(settings, transport, RecordingTelemetry())
    assert evaluator.env.pixels
    # the weights a pixel learner publishes load, and an episode runs on frames
    learner = get_builder("static").make_learner(
        EnvSpec.of_tasks("reach-v3", "pixels", 64), settings.net, SACConfig.preset("tiny"), 0
    )
    report = evaluator._evaluate(
        EvalRequest(learner_started_at=1.0, version=1, env_steps=1, tensors=policy_state_bytes(learner.network))
    )
    assert report.episodes == 1
