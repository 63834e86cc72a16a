"""Known-answer tests of the seed-001 CLfD metrics (DTW, quaternion error, continual-learning criteria)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modec.clfd.metrics import (
    accuracy_matrix,
    backward_transfer,
    backward_transfer_plus,
    cl_accuracy,
    cl_score,
    cl_stability,
    cl_summary,
    dtw_error,
    final_model_size,
    model_size_efficiency,
    quaternion_distance,
    quaternion_error,
    remembering,
    samples_storage_size_efficiency,
    threshold_accuracy,
    time_efficiency,
)

NAN = float("nan")


def _axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """Scalar-first unit quaternion of a rotation by ``angle`` about ``axis``."""
    u = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * u])


def _naive_dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Textbook double loop of the DTW recursion, Euclidean cost, summed path cost."""
    n, m = len(a), len(b)
    d = np.full((n + 1, m + 1), np.inf)
    d[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            d[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
    return float(d[n, m])


# --------------------------------------------------------------------------- DTW


def test_dtw_of_a_trajectory_with_itself_is_zero() -> None:
    traj = np.random.default_rng(1).normal(size=(40, 3))
    assert dtw_error(traj, traj) == 0.0


def test_dtw_of_constant_trajectories_offset_by_d_is_d_times_the_longer_length() -> None:
    # Every cell costs d; the cheapest anchored path visits max(n, m) cells.
    d = 0.25
    a = np.zeros((4, 3))
    b = np.tile([0.0, d, 0.0], (7, 1))
    assert dtw_error(a, b) == pytest.approx(7 * d, rel=1e-12)
    assert dtw_error(np.zeros((5, 3)), b[:5]) == pytest.approx(5 * d, rel=1e-12)


def test_dtw_of_a_time_warped_copy_is_zero() -> None:
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.0], [2.0, 0.0, 1.0], [3.0, 1.0, 1.0]])
    warped = p[[0, 0, 0, 1, 2, 2, 3, 3]]  # repeated samples = a slower demonstration
    assert dtw_error(p, warped) == 0.0
    assert dtw_error(warped, p) == 0.0


def test_dtw_hand_computed_3x3() -> None:
    # a = 0, 1, 2 against b = 0, 2, 2 (1-D points). Cost |a_i - b_j|:
    #   [[0, 2, 2], [1, 1, 1], [2, 0, 0]]
    # cumulative: [[0, 2, 4], [1, 1, 2], [3, 1, 1]] -> 1 (path (0,0) (1,0|1) (2,1) (2,2)).
    a = np.array([[0.0], [1.0], [2.0]])
    b = np.array([[0.0], [2.0], [2.0]])
    assert dtw_error(a, b) == pytest.approx(1.0, abs=1e-15)


def test_dtw_uses_the_euclidean_point_cost() -> None:
    # A single pair of points at (0, 0) and (3, 4): Euclidean 5 (L1 would give 7, squared 25).
    assert dtw_error([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(5.0)
    # Two points against one: the path must visit both cells, 5 + 5.
    assert dtw_error([[0.0, 0.0], [0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(10.0)


def test_dtw_matches_the_double_loop_and_is_symmetric() -> None:
    rng = np.random.default_rng(7)
    for n, m in [(1, 6), (6, 1), (2, 3), (17, 11), (11, 17), (25, 25)]:
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        expected = _naive_dtw(a, b)
        assert dtw_error(a, b) == pytest.approx(expected, rel=1e-12)
        assert dtw_error(b, a) == pytest.approx(expected, rel=1e-12)


def test_dtw_of_1000_step_trajectories_offset_by_a_constant() -> None:
    # The seed's trajectories have 1000 steps. Every cell costs at least the offset 0.01 and a path
    # has at least 1000 cells, so the diagonal (cost exactly 0.01 per cell) is optimal: 1000 * 0.01.
    t = np.linspace(0.0, 1.0, 1000)
    a = np.stack([t, np.sin(3 * t), np.zeros_like(t)], axis=1)
    b = a + np.array([0.0, 0.0, 0.01])
    assert dtw_error(a, b) == pytest.approx(1000 * 0.01, rel=1e-9)


@pytest.mark.parametrize(
    ("a", "b", "message"),
    [
        (np.zeros((0, 3)), np.zeros((3, 3)), "empty"),
        (np.zeros((3, 3)), np.zeros((0, 3)), "empty"),
        (np.zeros((3, 3)), np.zeros((3, 2)), "dimensions differ"),
        (np.zeros(3), np.zeros((3, 1)), r"shape \(T, D\)"),
        (np.zeros((2, 2, 2)), np.zeros((2, 2)), r"shape \(T, D\)"),
        (np.array([[0.0], [np.nan]]), np.zeros((2, 1)), "non-finite"),
    ],
)
def test_dtw_rejects_bad_trajectories(a: np.ndarray, b: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        dtw_error(a, b)


# --------------------------------------------------------------------------- quaternion error


def test_quaternion_distance_of_q_to_itself_and_to_minus_q_is_zero() -> None:
    q = _axis_angle((1.0, -2.0, 0.5), 1.1)
    assert quaternion_distance(q, q) == pytest.approx(0.0, abs=1e-12)
    assert quaternion_distance(q, -q) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("angle", [1e-8, 0.3, 1.0, 2.5, math.pi])
def test_quaternion_distance_from_identity_is_the_rotation_angle(angle: float) -> None:
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    q = _axis_angle((1.0, 2.0, 3.0), angle)
    assert quaternion_distance(identity, q) == pytest.approx(angle, rel=1e-9)
    assert quaternion_distance(q, identity) == pytest.approx(angle, rel=1e-9)


def test_quaternion_distance_takes_the_short_way_round() -> None:
    # A rotation by 1.5 pi is a rotation by 0.5 pi the other way.
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    q = _axis_angle((0.0, 0.0, 1.0), 1.5 * math.pi)
    assert quaternion_distance(identity, q) == pytest.approx(0.5 * math.pi, rel=1e-12)


def test_quaternion_distance_is_invariant_to_a_common_right_rotation() -> None:
    # (q1 r) * conj(q2 r) = q1 * conj(q2).
    q1, q2 = _axis_angle((1.0, 0.0, 0.0), 0.4), _axis_angle((0.0, 1.0, 1.0), 0.9)
    r = _axis_angle((3.0, -1.0, 2.0), 2.2)

    def mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
        w = p[0] * q[0] - p[1:] @ q[1:]
        return np.concatenate([[w], p[0] * q[1:] + q[0] * p[1:] + np.cross(p[1:], q[1:])])

    assert quaternion_distance(mul(q1, r), mul(q2, r)) == pytest.approx(float(quaternion_distance(q1, q2)))


def test_quaternion_error_is_the_time_mean_and_ignores_sign_flips() -> None:
    angles = [0.2, 0.4, 0.9]
    demo = np.array([_axis_angle((0.0, 1.0, 0.0), 0.3 * k) for k in range(3)])
    # predicted[t] = rotation by angles[t] about x applied after demo[t], with alternating signs
    pred = []
    for t, a in enumerate(angles):
        e, d = _axis_angle((1.0, 0.0, 0.0), a), demo[t]
        w = e[0] * d[0] - e[1:] @ d[1:]
        prod = np.concatenate([[w], e[0] * d[1:] + d[0] * e[1:] + np.cross(e[1:], d[1:])])
        pred.append(prod * (-1) ** t)
    assert quaternion_error(np.array(pred), demo) == pytest.approx(np.mean(angles), rel=1e-12)
    assert quaternion_error(demo, -demo) == pytest.approx(0.0, abs=1e-12)


def test_quaternion_error_accepts_slightly_off_unit_quaternions() -> None:
    q = np.array([_axis_angle((0.0, 0.0, 1.0), 0.5)])
    assert quaternion_error(q * (1 + 5e-4), q) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("q1", "q2", "message"),
    [
        (np.array([[1.0, 0.0, 0.0, 0.0]]) * 1.1, np.array([[1.0, 0.0, 0.0, 0.0]]), "not a unit quaternion"),
        (np.zeros((1, 4)), np.array([[1.0, 0.0, 0.0, 0.0]]), "not a unit quaternion"),
        (np.zeros((0, 4)), np.zeros((0, 4)), "empty"),
        (np.array([[1.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]]), r"shape \(T, 4\)"),
        (np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]), np.array([[1.0, 0, 0, 0]]), "differ in shape"),
        (np.array([[np.nan, 0, 0, 0]]), np.array([[1.0, 0, 0, 0]]), "non-finite"),
    ],
)
def test_quaternion_error_rejects_bad_input(q1: np.ndarray, q2: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        quaternion_error(q1, q2)


# --------------------------------------------------------------------------- errors to accuracies


def test_threshold_accuracy_counts_errors_at_most_the_threshold() -> None:
    assert threshold_accuracy([0.5, 1.0, 1.5, 3.0], threshold=1.0) == pytest.approx(0.5)  # 1.0 counts
    assert threshold_accuracy([2.0, 3.0], threshold=1.0) == 0.0


def test_accuracy_matrix_from_per_demonstration_errors() -> None:
    errors = np.full((2, 2, 4), NAN)  # upper triangle never evaluated
    errors[0, 0] = [0.1, 0.2, 0.3, 5.0]
    errors[1, 0] = [0.1, 4.0, 5.0, 6.0]
    errors[1, 1] = [0.0, 0.0, 1.0, 1.0]
    r = accuracy_matrix(errors, threshold=1.0)
    assert r[0, 0] == pytest.approx(0.75)
    assert r[1, 0] == pytest.approx(0.25)
    assert r[1, 1] == pytest.approx(1.0)
    assert np.isnan(r[0, 1])
    per_task = accuracy_matrix(errors, threshold=[0.25, 0.5])  # task 0's errors against 0.25, task 1's against 0.5
    assert per_task[0, 0] == pytest.approx(0.5) and per_task[1, 0] == pytest.approx(0.25)
    assert per_task[1, 1] == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"one per task, shape \(2,\)"):
        accuracy_matrix(errors, threshold=[1.0, 1.0, 1.0])


def test_accuracy_matrix_rejects_bad_errors() -> None:
    with pytest.raises(ValueError, match="square"):
        accuracy_matrix(np.zeros((2, 3, 4)), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        accuracy_matrix(np.array([[NAN, 0.0], [0.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="negative values"):
        accuracy_matrix(np.array([[-1.0, 0.0], [0.0, 0.0]]), 1.0)
    with pytest.raises(ValueError, match="threshold"):
        accuracy_matrix(np.zeros((2, 2)), -1.0)
    with pytest.raises(ValueError, match=r"\(K,\)"):
        threshold_accuracy([], 1.0)


# --------------------------------------------------------------------------- ACC, BWT, REM

HAND = np.array(
    [
        [0.9, NAN, NAN],
        [0.7, 0.8, NAN],
        [0.6, 0.8, 1.0],
    ]
)


def test_hand_computed_three_task_matrix() -> None:
    # ACC = (0.9 + 0.7 + 0.8 + 0.6 + 0.8 + 1.0) / 6 = 0.8
    # BWT = ((0.7 - 0.9) + (0.6 - 0.9) + (0.8 - 0.8)) / 3 = -0.5 / 3
    # REM = 1 - 0.5 / 3, BWT+ = 0
    assert cl_accuracy(HAND) == pytest.approx(0.8, rel=1e-12)
    assert backward_transfer(HAND) == pytest.approx(-0.5 / 3, rel=1e-12)
    assert remembering(HAND) == pytest.approx(1 - 0.5 / 3, rel=1e-12)
    assert backward_transfer_plus(HAND) == 0.0


def test_upper_triangle_is_ignored() -> None:
    filled = np.where(np.isnan(HAND), 123.0, HAND)
    assert cl_accuracy(filled) == cl_accuracy(HAND)
    assert backward_transfer(filled) == backward_transfer(HAND)


def test_no_forgetting_gives_rem_one() -> None:
    steady = np.array([[0.5, 0, 0], [0.5, 0.7, 0], [0.5, 0.7, 0.2]])
    assert backward_transfer(steady) == 0.0
    assert remembering(steady) == 1.0


def test_improving_old_tasks_gives_positive_bwt_plus_and_rem_one() -> None:
    # BWT = ((0.6 - 0.4) + (0.8 - 0.4) + (0.9 - 0.5)) / 3 = 1.0 / 3
    better = np.array([[0.4, 0, 0], [0.6, 0.5, 0], [0.8, 0.9, 1.0]])
    assert backward_transfer(better) == pytest.approx(1 / 3, rel=1e-12)
    assert backward_transfer_plus(better) == pytest.approx(1 / 3, rel=1e-12)
    assert remembering(better) == 1.0


def test_forgetting_errors_through_thresholds_lowers_rem() -> None:
    # Task 0 is accurate when learnt (error 0.5), forgotten later (error 2.0): with threshold 1
    # R = [[1, -], [0, 1]] so BWT = -1 and REM = 0; ACC = 2 / 3.
    errors = np.array([[0.5, NAN], [2.0, 0.5]])
    r = accuracy_matrix(errors, threshold=1.0)
    assert cl_accuracy(r) == pytest.approx(2 / 3)
    assert remembering(r) == 0.0


@pytest.mark.parametrize(
    ("matrix", "message"),
    [
        (np.zeros((2, 3)), "square"),
        (np.zeros(3), "2-D"),
        (np.zeros((2, 2, 2)), "2-D"),
        (np.array([[NAN, 0.0], [0.0, 0.0]]), "non-finite"),
    ],
)
def test_cl_matrix_functions_reject_bad_matrices(matrix: np.ndarray, message: str) -> None:
    for fn in (cl_accuracy, backward_transfer, remembering):
        with pytest.raises(ValueError, match=message):
            fn(matrix)


def test_bwt_needs_two_tasks() -> None:
    assert cl_accuracy([[0.7]]) == pytest.approx(0.7)
    with pytest.raises(ValueError, match="at least 2"):
        remembering([[0.7]])


# --------------------------------------------------------------------------- MS, SSS, TE, FS


def test_model_size_efficiency() -> None:
    assert model_size_efficiency([100, 100, 100]) == 1.0
    assert model_size_efficiency([100, 200, 400]) == pytest.approx((1 + 0.5 + 0.25) / 3)
    assert model_size_efficiency([400, 200]) == 1.0  # a shrinking model is capped at 1
    with pytest.raises(ValueError, match="positive"):
        model_size_efficiency([100, 0])
    with pytest.raises(ValueError, match=r"shape \(N,\)"):
        model_size_efficiency([])


def test_samples_storage_size_efficiency() -> None:
    assert samples_storage_size_efficiency([0, 0, 0], dataset_size=3) == 1.0
    # Auddy et al.'s replay baseline: all of tasks 0..i kept, 3 tasks in all -> 1 - (2 / 3)
    assert samples_storage_size_efficiency([1, 2, 3], dataset_size=3) == pytest.approx(1 / 3)
    assert samples_storage_size_efficiency([5, 5], dataset_size=3) == 0.0
    with pytest.raises(ValueError, match="dataset_size"):
        samples_storage_size_efficiency([0, 0], dataset_size=0)
    with pytest.raises(ValueError, match="non-negative"):
        samples_storage_size_efficiency([-1, 0], dataset_size=3)


def test_time_efficiency() -> None:
    assert time_efficiency([10.0, 20.0, 40.0]) == pytest.approx(7 / 12)
    assert time_efficiency([10.0, 5.0]) == 1.0
    with pytest.raises(ValueError, match="positive"):
        time_efficiency([10.0, -1.0])


def test_final_model_size() -> None:
    np.testing.assert_allclose(final_model_size([300, 100, 150]), [0.0, 2 / 3, 0.5])
    with pytest.raises(ValueError, match="positive"):
        final_model_size([300, 0])


# --------------------------------------------------------------------------- CL_score, CL_stab

# Seed 001, Table B.1 (NODE, Adam): ACC REM MS TE FS SSS | CL_sco CL_stab
TABLE_B1 = {
    "HN": ([0.858765, 0.978395, 0.999930, 0.695162, 0.000000, 1.000000], 0.755375, 0.611595),
    "CHN": ([0.960494, 0.980864, 0.999643, 0.700547, 0.802754, 1.000000], 0.907384, 0.874271),
}


@pytest.mark.parametrize("method", sorted(TABLE_B1))
def test_score_and_stability_reproduce_the_seed_table(method: str) -> None:
    criteria, score, stab = TABLE_B1[method]
    assert cl_score(criteria) == pytest.approx(score, abs=1e-6)
    assert cl_stability(criteria) == pytest.approx(stab, abs=1e-6)


def test_cl_stability_of_equal_criteria_is_one() -> None:
    assert cl_stability([0.4] * 6) == 1.0


def test_cl_stability_is_one_minus_the_sample_std() -> None:
    # criteria 0 and 1: mean 0.5, sample variance ((0.5)^2 + (0.5)^2) / 1 = 0.5
    assert cl_stability([0.0, 1.0]) == pytest.approx(1 - math.sqrt(0.5), rel=1e-12)


def test_cl_score_with_weights() -> None:
    assert cl_score([0.2, 0.8], weights=[0.75, 0.25]) == pytest.approx(0.35)
    with pytest.raises(ValueError, match="sum to 1"):
        cl_score([0.2, 0.8], weights=[0.5, 0.6])
    with pytest.raises(ValueError, match="shape"):
        cl_score([0.2, 0.8], weights=[1.0])
    with pytest.raises(ValueError, match="at least 2"):
        cl_stability([0.5])


def test_cl_summary_of_a_hand_computed_run() -> None:
    row = cl_summary(HAND, model_sizes=[100, 200, 400], train_times=[10.0, 10.0, 10.0], fs=0.5)
    criteria = [0.8, 1 - 0.5 / 3, 7 / 12, 1.0, 0.5, 1.0]
    expected = dict(zip(["ACC", "REM", "MS", "TE", "FS", "SSS"], criteria, strict=True))
    for key, value in expected.items():
        assert row[key] == pytest.approx(value, rel=1e-12), key
    assert row["CL_sco"] == pytest.approx(np.mean(criteria), rel=1e-12)
    assert row["CL_stab"] == pytest.approx(1 - np.std(criteria, ddof=1), rel=1e-12)
    with pytest.raises(ValueError, match="one entry per task"):
        cl_summary(HAND, model_sizes=[100, 200], train_times=[1.0, 1.0, 1.0], fs=0.5)
    with pytest.raises(ValueError, match="fs must be in"):
        cl_summary(HAND, model_sizes=[100, 200, 400], train_times=[1.0, 1.0, 1.0], fs=1.5)
