"""The in-training evaluator: every evaluation runs the same episodes (every task, the run's goals)."""

from __future__ import annotations

from modec.envs import TRAINING_EVAL_SEED, sample_goals
from modec.policies import EnvSpec, get_builder
from modec.reporting.telemetry import RecordingTelemetry
from modec.sac.config import SACConfig
from modec.wire.models import EvalRequest
from modec.wire.weights import policy_state_bytes
from services.actor.evaluator import EvaluatorService, EvaluatorSettings

TASKS = "reach-v3,button-press-v3,door-open-v3"


def evaluator_of(zenoh_mesh, **settings) -> EvaluatorService:
    (transport,) = zenoh_mesh(1)
    base = {
        "run_id": "evaluator-test",
        "actor_id": "evaluator",
        "device": "orin",
        "tasks": TASKS,
        "max_episode_steps": 30,
        "rerun": False,
        "flow_control": False,
        "net": {"hidden": 32},
    }
    return EvaluatorService(EvaluatorSettings(**{**base, **settings}), transport, RecordingTelemetry())


def goals_run(evaluator: EvaluatorService) -> list[tuple[str, int]]:
    """(task, variation) of every episode of one evaluation, read back from the env."""
    env = evaluator.env
    env.rewind()
    seen = []
    for _ in range(evaluator.episodes):
        env.reset()
        seen.append((env.task_name, env.goal.variation))
    return seen


def test_each_evaluation_runs_every_task_on_the_same_goals_of_the_runs_seed(zenoh_mesh) -> None:
    evaluator = evaluator_of(zenoh_mesh, seed=4)
    tensors = policy_state_bytes(evaluator.policy.network)
    reports = [
        evaluator._evaluate(EvalRequest(learner_started_at=1.0, version=v, env_steps=100 * v, tensors=tensors))
        for v in (1, 2)
    ]
    assert [r.episodes for r in reports] == [9, 9]  # 3 goals (the default) x 3 tasks
    # the same weights on the same episodes: the same result
    assert reports[0].mean_return == reports[1].mean_return
    assert reports[0].success_rate == reports[1].success_rate
    for r in reports:  # the rate with its Wilson interval
        assert 0 <= r.success_lo <= r.success_rate <= r.success_hi <= 1 and r.success_hi - r.success_lo > 0.2
    # the goals: the sampler's for the run's seed and the training evaluation seed, task by task round-robin
    goals = sample_goals(4, TRAINING_EVAL_SEED, [0, 1, 2], 3)
    names = TASKS.split(",")
    assert goals_run(evaluator) == [(names[t], goals[t][g]) for g in range(3) for t in range(3)]
    other = evaluator_of(zenoh_mesh, seed=5)  # another run: other goals
    assert goals_run(other) != goals_run(evaluator)


def test_eval_goals_and_episodes_set_how_many_episodes(zenoh_mesh) -> None:
    assert evaluator_of(zenoh_mesh, eval={"goals": 2}).episodes == 6
    fewer = evaluator_of(zenoh_mesh, eval={"episodes": 2})  # the first 2: each of the first tasks' first goal
    assert fewer.episodes == 2 and [t for t, _ in goals_run(fewer)] == ["reach-v3", "button-press-v3"]
    more = evaluator_of(zenoh_mesh, eval={"episodes": 12})  # more than 3 x 3: 4 goals a task
    assert more.goals == 4 and len(set(goals_run(more))) == 12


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
        eval={"goals": 1},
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
