"""tracking.metrics: hand-computed answers for the errors, angle wrapping, decisions and latency."""

from __future__ import annotations

import math

import numpy as np
import pytest

from handreplay.tracking.metrics import (
    LOST_ERROR_MM,
    LOST_MIN_FRAMES,
    Segment,
    action_fraction,
    angle_errors,
    confusion_counts,
    decision_correct,
    joint_errors,
    lost_frames,
    masked_mean,
    mcp_aligned_errors,
    pixel_errors,
    procrustes_align,
    procrustes_errors,
    root_aligned_errors,
    scored_joints,
    segments,
    switching_latencies,
    wrist_aligned_errors,
)


def _hand(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 0.05, (21, 3)) + [0.0, 0.0, 0.5]


def test_a_known_translation_gives_its_length_as_mpjpe_and_wrist_alignment_removes_it() -> None:
    truth = _hand()
    shifted = truth + [0.003, 0.004, 0.0]  # 5 mm
    assert np.allclose(joint_errors(shifted, truth), 0.005)
    assert np.allclose(wrist_aligned_errors(shifted, truth), 0.0)


def test_wrist_aligned_error_is_the_error_of_the_rest_relative_to_the_wrist() -> None:
    truth = np.zeros((21, 3))
    estimate = np.zeros((21, 3))
    estimate[0] = [0.01, 0.0, 0.0]  # wrist 1 cm off, the rest right: relative to the wrist, all others 1 cm off
    estimate[5] = [0.0, 0.02, 0.0]
    wa = wrist_aligned_errors(estimate, truth)
    assert wa[0] == 0.0
    assert math.isclose(wa[5], math.hypot(0.01, 0.02))
    assert np.allclose(np.delete(wa, [0, 5]), 0.01)


@pytest.mark.parametrize("seed", range(5))
def test_a_wrist_that_is_not_measured_does_not_count_however_far_off(seed: int) -> None:
    # An estimate exact at every measured joint (1-20), its wrist anywhere: a recording whose joint 0 is not
    # measured scores it 0 on every joint; one whose wrist is measured scores the moved wrist on all 20 others.
    rng = np.random.default_rng(seed)
    truth = _hand(seed) + rng.normal(0.0, 0.1, 3)
    estimate = truth.copy()
    offset = rng.normal(0.0, 0.05, 3)
    estimate[0] += offset
    unmeasured = root_aligned_errors(estimate, truth, wrist_measured=False)
    assert np.allclose(unmeasured[1:], 0.0, atol=1e-15)
    assert np.allclose(joint_errors(estimate, truth)[scored_joints(False)], 0.0)
    measured = root_aligned_errors(estimate, truth)
    np.testing.assert_array_equal(measured, wrist_aligned_errors(estimate, truth))
    assert np.allclose(measured[1:], np.linalg.norm(offset))
    assert scored_joints().all() and not scored_joints(False)[0] and scored_joints(False)[1:].all()


def test_mcp_alignment_removes_a_translation_and_keeps_an_error_relative_to_the_mcps() -> None:
    truth = np.stack([_hand(1), _hand(2)])
    shifted = truth + [0.02, -0.01, 0.3]
    assert np.allclose(mcp_aligned_errors(shifted, truth), 0.0)
    estimate = truth.copy()
    estimate[:, 5] += [0.004, 0.0, 0.0]  # one MCP 4 mm off moves their centroid 1 mm: every other joint 1 mm off
    e = mcp_aligned_errors(estimate, truth)
    assert e.shape == (2, 21)
    assert np.allclose(e[:, 5], 0.003) and np.allclose(np.delete(e, 5, axis=1), 0.001)


def test_pixel_errors_are_euclidean_and_batch_over_frames() -> None:
    truth = np.zeros((2, 21, 2))
    estimate = truth.copy()
    estimate[1, 3] = [3.0, 4.0]
    px = pixel_errors(estimate, truth)
    assert px.shape == (2, 21) and px[1, 3] == 5.0 and px.sum() == 5.0


@pytest.mark.parametrize(("a", "b", "expected"), [
    (0.1, 0.3, 0.2),
    (math.pi - 0.1, -math.pi + 0.1, 0.2),  # across the +-pi seam: 0.2, not 2 pi - 0.2
    (0.0, 2 * math.pi, 0.0),
    (0.5, 0.5 - 4 * math.pi, 0.0),
    (math.pi / 2, -math.pi / 2, math.pi),
])
def test_angle_error_wraps_to_the_short_way_round(a: float, b: float, expected: float) -> None:
    assert angle_errors(np.array([a]), np.array([b]))[0] == pytest.approx(expected, abs=1e-12)


def test_masked_mean_gives_mean_and_count_and_nan_for_nothing() -> None:
    values = np.array([[1.0, 2.0], [3.0, 10.0]])
    assert masked_mean(values) == (4.0, 4)
    assert masked_mean(values, np.array([[True, False], [True, False]])) == (2.0, 2)
    mean, n = masked_mean(values, np.zeros((2, 2), dtype=bool))
    assert math.isnan(mean) and n == 0


def test_segments_are_maximal_runs() -> None:
    labels = ["free", "free", "a", "a", "a", "free", "b"]
    assert segments(labels) == [Segment("free", 0, 2), Segment("a", 2, 5), Segment("free", 5, 6), Segment("b", 6, 7)]
    assert segments([]) == []


def test_decision_accuracy_and_latency_on_a_hand_made_sequence() -> None:
    labels = ["free"] * 3 + ["a"] * 5 + ["free"] * 2 + ["b"] * 4 + ["a"] * 3
    decisions = ["free"] * 3 + ["free", "free", "a", "a", "a"] + ["a", "free"] + ["free"] * 4 + ["a"] * 3
    correct = decision_correct(decisions, labels)
    # a: 3 of 5 right (latency 2); free after a: 1 of 2; b: never (missed); last a: right from its first frame.
    assert correct.sum() == 3 + 3 + 1 + 0 + 3
    assert switching_latencies(decisions, labels) == [2, None, 0]
    assert action_fraction(decisions) == pytest.approx(7 / 17)


def test_a_wrong_action_counts_as_a_wrong_decision_and_no_detection() -> None:
    labels = ["free", "a", "a", "a"]
    decisions = ["free", "b", "b", "a"]
    assert decision_correct(decisions, labels).tolist() == [True, False, False, True]
    assert switching_latencies(decisions, labels) == [2]


def test_decisions_and_labels_must_have_one_entry_a_frame() -> None:
    with pytest.raises(ValueError, match="3 decisions for 2 labels"):
        decision_correct(["free"] * 3, ["free"] * 2)


def test_confusion_counts_rows_are_labels_columns_decisions() -> None:
    labels = ["free", "a", "a", "b", "b", "b"]
    decisions = ["free", "a", "b", "b", "b", "free"]
    counts = confusion_counts(labels, decisions, ["free", "a", "b"])
    assert counts.tolist() == [[1, 0, 0], [0, 1, 1], [1, 0, 2]]
    assert counts.sum() == len(labels)


def test_execution_recognition_and_late_frames_on_a_hand_made_sequence() -> None:
    from handreplay.tracking.metrics import execution_labels, late_execution_mask

    labels = ["free"] * 2 + ["a"] * 6 + ["free"] + ["b"] * 3 + ["c"] * 3
    decisions = ["free"] * 2 + ["free", "b", "a", "a", "a", "b"] + ["a"] + ["free", "free", "free"] + ["b", "c", "b"]
    # a: a x3 beats b x2; b: never decided (missed); c: b x2 beats c x1
    assert execution_labels(decisions, labels) == [("a", "a"), ("b", "free"), ("c", "b")]
    late = late_execution_mask(labels)
    # first third skipped: 2 of a's 6 frames, 1 of b's 3, 1 of c's 3
    assert late.tolist() == [False] * 2 + [False, False] + [True] * 4 + [False] + [False, True, True] + [False, True, True]
    with pytest.raises(ValueError):
        execution_labels(decisions[:-1], labels)


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix()


def test_procrustes_removes_a_known_similarity_exactly() -> None:
    truth = _hand(1)
    R = _rotation(np.array([0.3, -1.2, 0.7]))
    estimate = 0.6 * truth @ R.T + [0.1, -0.2, 0.4]  # the same hand, smaller, turned and moved
    assert np.allclose(procrustes_align(estimate, truth), truth, atol=1e-12)
    assert np.allclose(procrustes_errors(estimate, truth), 0.0, atol=1e-12)
    assert joint_errors(estimate, truth).mean() > 0.05


def test_procrustes_residual_matches_scipy_procrustes_disparity() -> None:
    # scipy.spatial.procrustes scales both sets to unit norm and reports the residual sum of squares
    # of the second after the optimal similarity onto the first: ours, in the truth's norm, divided.
    from scipy.spatial import procrustes

    rng = np.random.default_rng(3)
    for seed in range(5):
        truth = _hand(seed)
        R = _rotation(rng.normal(size=3))
        estimate = 1.3 * truth @ R.T + 0.004 * rng.normal(size=(21, 3)) + rng.normal(size=3)
        _, _, disparity = procrustes(truth, estimate)
        residual = np.sum((procrustes_align(estimate, truth) - truth) ** 2)
        centred = truth - truth.mean(axis=0)
        assert residual / np.sum(centred**2) == pytest.approx(disparity, rel=1e-9)


def test_procrustes_of_a_hand_computed_case() -> None:
    # A cross in the xy plane; the estimate stretches its x arm to twice the length. By symmetry the
    # best rotation is the identity (X^T Y = diag(4, 2, 0)) and the best scale tr(X^T Y) / |X|^2 =
    # (2 + 2 + 1 + 1) / (4 + 4 + 1 + 1) = 0.6: the x arm lands at +-1.2 (error 0.2), the y arm at
    # +-0.6 (error 0.4), so the PA error is 0.3 on average.
    truth = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])
    estimate = np.array([[2.0, 0, 0], [-2.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]]) + [0.5, 0.5, 3.0]
    assert np.allclose(procrustes_align(estimate, truth), 0.6 * (estimate - estimate.mean(axis=0)))
    assert np.allclose(procrustes_errors(estimate, truth), [0.2, 0.2, 0.4, 0.4])


def test_procrustes_never_reflects_and_batches_over_frames() -> None:
    truth = _hand(4)
    mirrored = truth * [-1.0, 1.0, 1.0]  # a left hand: no rotation makes it the right one
    errors = procrustes_errors(np.stack([truth, mirrored]), np.stack([truth, truth]))
    assert errors.shape == (2, 21)
    assert np.allclose(errors[0], 0.0, atol=1e-12) and errors[1].mean() > 0.005


def test_lost_frames_need_a_long_enough_run_above_the_threshold() -> None:
    err = np.full(40, 5.0)
    err[3:12] = 50.0  # 9 frames: a glitch, not a lost track
    err[20:30] = 31.0  # 10 frames: lost
    err[35] = np.nan
    lost = lost_frames(err)
    assert not lost[3:12].any()
    assert lost[20:30].all() and lost.sum() == 10
    assert lost_frames(np.full(12, 30.0)).sum() == 0  # "above" is strict
    assert lost_frames(np.full(12, 40.0), min_frames=13).sum() == 0
    gone = np.ones(40, dtype=bool)
    gone[25] = False  # the hand out of view on one frame splits the run into 5 + 4 frames
    assert lost_frames(err, gone).sum() == 0
    assert LOST_ERROR_MM == 30.0 and LOST_MIN_FRAMES == 10
