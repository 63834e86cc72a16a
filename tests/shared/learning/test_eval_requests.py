"""modec.learning.eval_requests: when the learner asks for an evaluation, and which version is best."""

from __future__ import annotations

import time

import pytest

from modec.learning.eval_requests import TrainingEvaluation
from modec.wire.models import EvalReport


def report(version: int, success: float, ret: float, started_at: float = 1.0) -> EvalReport:
    return EvalReport(
        learner_started_at=started_at, version=version, env_steps=version * 100, episodes=5,
        success_rate=success, success_lo=max(0.0, success - 0.2), success_hi=min(1.0, success + 0.3),
        mean_return=ret, miss_rate=0.01,
    )  # fmt: skip


def test_each_point_of_the_curve_carries_its_episodes_interval_and_learner_time() -> None:
    started = time.time() - 30.0  # a learner that has run 30 s when it asks
    evaluation = TrainingEvaluation(every=100, learner_started_at=started)
    evaluation.request(1, 100, b"w1" * 4)
    evaluation.take(report(1, 0.4, 3.0, started_at=started))
    (point,) = evaluation.curve
    assert 30.0 <= point.pop("learner_s") < 3600.0  # the seconds it had run when the weights were taken
    assert point == {
        "version": 1, "env_steps": 100, "episodes": 5, "success_rate": 0.4, "success_lo": 0.2, "success_hi": 0.7,
        "mean_return": 3.0, "miss_rate": 0.01,
    }  # fmt: skip
    with pytest.raises(ValueError, match="must hold success_rate"):  # an interval that misses its own rate
        EvalReport(**{**report(1, 0.4, 3.0).model_dump(), "success_lo": 0.5})


def test_requests_come_every_n_steps_and_carry_the_snapshot() -> None:
    evaluation = TrainingEvaluation(every=1000, learner_started_at=1.0)
    assert not evaluation.due(999) and evaluation.due(1000)
    request = evaluation.request(version=3, received=2500, tensors=b"weights-v3")
    assert request.version == 3 and request.env_steps == 2500 and request.tensors == b"weights-v3"
    assert not evaluation.due(2999) and evaluation.due(3000)  # the next one after the steps already passed
    assert not TrainingEvaluation(every=0, learner_started_at=1.0).due(10**9)


def test_the_best_version_is_the_most_successful_then_the_highest_return() -> None:
    evaluation = TrainingEvaluation(every=100, learner_started_at=1.0)
    for v in (1, 2, 3, 4):
        evaluation.request(v, v * 100, f"w{v}".encode() * 4)
    assert evaluation.take(report(1, 0.2, 10.0)) == b"w1w1w1w1"
    assert evaluation.take(report(2, 0.2, 5.0)) is None  # same success, lower return
    assert evaluation.take(report(3, 0.6, 1.0)) == b"w3w3w3w3"
    assert evaluation.take(report(4, 0.4, 99.0)) is None  # a late collapse does not replace the best
    assert evaluation.best["version"] == 3 and [p["version"] for p in evaluation.curve] == [1, 2, 3, 4]
    # another learner's report, or one taken already, is refused
    assert evaluation.take(report(3, 1.0, 1.0)) is None and evaluation.take(report(9, 1.0, 1.0, started_at=2.0)) is None
    assert evaluation.rejected == 2
    restored = TrainingEvaluation(every=100, learner_started_at=5.0)
    restored.restore(evaluation.state())
    assert (
        restored.best == evaluation.best
        and restored.curve == evaluation.curve
        and restored.next_at == evaluation.next_at
    )


def test_it_waits_for_the_newest_request_only_since_the_evaluator_drops_overtaken_ones() -> None:
    evaluation = TrainingEvaluation(every=100, learner_started_at=1.0)
    assert not evaluation.waiting(99) and evaluation.waiting(100)  # due, not yet asked for
    evaluation.request(1, 100, b"w1" * 4)
    evaluation.request(2, 200, b"w2" * 4)  # overtakes 1 while the evaluator is busy
    assert evaluation.waiting(200)
    evaluation.take(report(1, 0.0, 1.0))  # an older one coming back is not the one awaited
    assert evaluation.waiting(200)
    evaluation.take(report(2, 0.0, 1.0))
    assert not evaluation.waiting(299) and evaluation.waiting(300)
    assert not TrainingEvaluation(every=0, learner_started_at=1.0).waiting(10**9)


def test_the_same_weights_asked_for_twice_make_two_points() -> None:
    """No update between two evaluations (learning has not started): both points are kept."""
    evaluation = TrainingEvaluation(every=100, learner_started_at=1.0)
    evaluation.request(0, 100, b"w0" * 4)
    evaluation.request(0, 200, b"w0" * 4)
    at = [report(0, 0.0, 1.0).model_copy(update={"env_steps": steps}) for steps in (100, 200)]
    evaluation.take(at[0])
    assert evaluation.waiting(200)  # the newest, at 200 steps, is still out
    evaluation.take(at[1])
    assert [p["env_steps"] for p in evaluation.curve] == [100, 200] and not evaluation.waiting(299)
    assert evaluation.take(at[1]) is None and evaluation.rejected == 1  # taken already


def test_reports_of_the_newest_requests_are_taken_however_fast_versions_go_by() -> None:
    from modec.learning.eval_requests import KEEP

    evaluation = TrainingEvaluation(every=100, learner_started_at=1.0)
    versions = [7 * i for i in range(1, KEEP + 3)]  # many updates between evaluations
    for v in versions:
        evaluation.request(v, v * 100, b"w" * 8)
    for v in versions:
        evaluation.take(report(v, 0.0, 1.0))
    assert [p["version"] for p in evaluation.curve] == versions[-KEEP:]  # the oldest two were overtaken
    assert evaluation.rejected == 2 and not evaluation.waiting(versions[-1] * 100)
