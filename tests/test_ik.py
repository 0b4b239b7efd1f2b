"""Tests for tracking.ik: synthetic round trips, bounds, agreement with scipy, real data."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares

from handreplay.tracking import hand_model as hm
from handreplay.tracking import ik
from handreplay.tracking.rotations import quat_to_matrix, rotvec_to_matrix


def _poses(n: int, seed: int, margin: float = 0.0) -> np.ndarray:
    """Random poses with angles uniform inside the limits shrunk by ``margin`` (fraction)."""
    rng = np.random.default_rng(seed)
    lo, hi = hm.POSE_LOWER[7:], hm.POSE_UPPER[7:]
    span = hi - lo
    poses = np.empty((n, 27))
    poses[:, 0:2] = rng.uniform(-0.15, 0.15, (n, 2))
    poses[:, 2] = rng.uniform(0.4, 1.0, n)
    q = rng.normal(size=(n, 4))
    poses[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    poses[:, 7:] = rng.uniform(lo + margin * span, hi - margin * span, (n, 20))
    return poses


def _data_root() -> Path:
    env = os.environ.get("HANDREPLAY_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_fit_recovers_random_poses_within_limits() -> None:
    shape = hm.default_shape()
    poses = _poses(300, seed=0)
    joints = hm.forward_kinematics(poses, shape)
    fitted, residual = ik.fit_poses(joints, shape)
    assert residual.max() < 1e-6
    np.testing.assert_allclose(hm.forward_kinematics(fitted, shape), joints, atol=2e-6)
    assert np.all(fitted[:, 7:] >= hm.POSE_LOWER[7:]) and np.all(fitted[:, 7:] <= hm.POSE_UPPER[7:])


def test_fit_converges_with_tilted_joint_axes() -> None:
    # With tilts the closed-form start is only approximate: the iterations must finish the job.
    d = hm.default_shape().to_arrays()
    d["joint_tilts"] = np.random.default_rng(1).normal(scale=0.08, size=(5, 2, 3))
    shape = hm.HandShape.from_arrays(d)
    poses = _poses(100, seed=2, margin=0.1)
    joints = hm.forward_kinematics(poses, shape)
    start = ik.initial_poses(joints, shape)
    assert ik.joint_residual(start, joints, shape).max() > 1e-4
    _, residual = ik.fit_poses(joints, shape)
    assert np.median(residual) < 1e-7
    assert residual.max() < 1e-5


def test_calibration_reproduces_bone_lengths_and_palm() -> None:
    shape = hm.default_shape().scaled(0.93)
    poses = _poses(80, seed=3, margin=0.15)
    joints = hm.forward_kinematics(poses, shape)
    cal = ik.calibrate_shape(joints)
    np.testing.assert_allclose(cal.bone_lengths, shape.bone_lengths, atol=1e-12)
    np.testing.assert_allclose(cal.wrist, shape.wrist, atol=1e-12)
    np.testing.assert_allclose(cal.bases, shape.bases, atol=1e-12)
    _, residual = ik.fit_poses(joints, cal)
    # Rest frames are found up to the abduction zero (a gauge the prior fixes) and
    # slight prior bias: the fit is close, not exact.
    assert np.median(residual) < 1e-4
    assert residual.mean() < 5e-4


def test_calibration_ignores_invalid_frames_and_rejects_empty() -> None:
    shape = hm.default_shape()
    joints = hm.forward_kinematics(_poses(30, seed=4, margin=0.15), shape)
    with_nan = joints.copy()
    with_nan[[3, 7], 5, 1] = np.nan
    a = ik.calibrate_shape(with_nan)
    b = ik.calibrate_shape(np.delete(joints, [3, 7], axis=0))
    assert a == b
    with pytest.raises(ValueError):
        ik.calibrate_shape(np.full((4, 21, 3), np.nan))
    with pytest.raises(ValueError):
        ik.calibrate_shape(np.zeros((4, 20, 3)))


def test_fit_respects_limits_for_unreachable_targets() -> None:
    shape = hm.default_shape()
    poses = _poses(40, seed=5)
    poses[:, 7:] += np.random.default_rng(6).choice([-0.6, 0.6], size=(40, 20))  # many beyond the limits
    joints = hm.forward_kinematics(poses, shape)
    fitted, residual = ik.fit_poses(joints, shape)
    lo, hi = hm.POSE_LOWER[7:], hm.POSE_UPPER[7:]
    assert np.all(fitted[:, 7:] >= lo) and np.all(fitted[:, 7:] <= hi)
    assert np.any(np.isclose(fitted[:, 7:], lo) | np.isclose(fitted[:, 7:], hi))
    assert np.all(residual > 0.0)


def _scipy_fit(target: np.ndarray, shape: hm.HandShape, x0: np.ndarray) -> np.ndarray:
    lo, hi = hm.POSE_LOWER.copy(), hm.POSE_UPPER.copy()
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)

    def fun(x: np.ndarray) -> np.ndarray:
        return (hm.forward_kinematics(x, shape) - target).ravel()

    def jac(x: np.ndarray) -> np.ndarray:
        return hm.forward_kinematics_jacobian(x[None], shape)[1][0].reshape(63, 27)

    sol = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=500)
    return sol.x


def test_fit_matches_scipy_trf_on_noisy_targets() -> None:
    shape = hm.default_shape()
    poses = _poses(6, seed=7)
    rng = np.random.default_rng(8)
    joints = hm.forward_kinematics(poses, shape) + rng.normal(scale=0.004, size=(6, 21, 3))
    fitted, residual = ik.fit_poses(joints, shape)
    start = ik.initial_poses(joints, shape)
    for k in range(6):
        ref = _scipy_fit(joints[k], shape, start[k])
        ours = 0.5 * np.sum((hm.forward_kinematics(fitted[k], shape) - joints[k]) ** 2)
        theirs = 0.5 * np.sum((hm.forward_kinematics(ref, shape) - joints[k]) ** 2)
        # Same bounded minimum (to the solvers' tolerances) from the same start.
        assert ours <= theirs * (1.0 + 1e-4) + 1e-14
    assert np.all(residual > 1e-3)


def test_fit_marks_invalid_frames_and_uses_weights() -> None:
    shape = hm.default_shape()
    poses = _poses(5, seed=9, margin=0.1)
    joints = hm.forward_kinematics(poses, shape)
    broken = joints.copy()
    broken[2, 4, 0] = np.inf
    broken[:, 0] += 0.05  # wrist far off, but excluded by its zero weight
    weights = np.ones(21)
    weights[0] = 0.0
    fitted, residual = ik.fit_poses(broken, shape, weights=weights)
    assert np.all(np.isnan(fitted[2])) and np.isnan(residual[2])
    ok = [0, 1, 3, 4]
    assert residual[ok].max() < 1e-6
    np.testing.assert_allclose(hm.forward_kinematics(fitted[ok], shape)[:, 1:], joints[ok, 1:], atol=2e-6)
    with pytest.raises(ValueError):
        ik.fit_poses(joints, shape, weights=-weights)


def test_warm_start_never_worsens_a_frame() -> None:
    shape = hm.default_shape()
    # A smooth trajectory through strongly flexed poses, with noisy joints.
    a, b = _poses(2, seed=16, margin=0.05)
    s = np.linspace(0.0, 1.0, 40)[:, None]
    poses = (1 - s) * a + s * b
    poses[:, 3:7] /= np.linalg.norm(poses[:, 3:7], axis=1, keepdims=True)
    joints = hm.forward_kinematics(poses, shape) + np.random.default_rng(17).normal(scale=0.005, size=(40, 21, 3))
    cold, _ = ik.fit_poses(joints, shape, warm_start=False)
    warm, _ = ik.fit_poses(joints, shape, warm_start=True)
    cost = lambda p: np.sum((hm.forward_kinematics(p, shape) - joints) ** 2, axis=(1, 2))  # noqa: E731
    assert np.all(cost(warm) <= cost(cold) + 1e-15)
    np.testing.assert_array_equal(warm[0], cold[0])


def test_quaternions_are_sign_continuous() -> None:
    shape = hm.default_shape()
    # A full turn about the camera axis: qw crosses zero half-way.
    angle = np.linspace(0.0, 2.0 * np.pi, 25)
    poses = np.tile(hm.neutral_pose((0.0, 0.0, 0.6)), (25, 1))
    poses[:, 3] = np.cos(angle / 2)
    poses[:, 6] = np.sin(angle / 2)
    fitted, residual = ik.fit_poses(hm.forward_kinematics(poses, shape), shape)
    assert residual.max() < 1e-6
    q = fitted[:, 3:7]
    assert np.all(np.einsum("ni,ni->n", q[1:], q[:-1]) > 0.0)
    assert q[0, 0] > 0.0 and q[-1, 0] < 0.0


def test_fit_from_given_init() -> None:
    shape = hm.default_shape()
    poses = _poses(10, seed=10, margin=0.1)
    joints = hm.forward_kinematics(poses, shape)
    start = poses.copy()
    start[:, 7:] += 0.05
    start[:, 0:3] += 0.01
    fitted, residual = ik.fit_poses(joints, shape, init=start)
    assert residual.max() < 1e-6
    _, residual_one = ik.fit_poses(joints, shape, init=hm.neutral_pose(poses[0, 0:3]))
    assert np.median(residual_one) < 1e-3


def test_fit_is_deterministic() -> None:
    shape = hm.default_shape()
    joints = hm.forward_kinematics(_poses(20, seed=11), shape) + np.random.default_rng(12).normal(scale=0.003, size=(20, 21, 3))
    a = ik.fit_poses(joints, shape)
    b = ik.fit_poses(joints, shape)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()


def test_kabsch_recovers_rigid_motion() -> None:
    rng = np.random.default_rng(13)
    model = rng.normal(size=(6, 3))
    R = rotvec_to_matrix(rng.normal(size=(4, 3)))
    t = rng.normal(size=(4, 3))
    Rk, tk = ik.kabsch(model, np.einsum("nij,mj->nmi", R, model) + t[:, None])
    np.testing.assert_allclose(Rk, R, atol=1e-12)
    np.testing.assert_allclose(tk, t, atol=1e-12)


def test_wrist_from_palm_centre_inverts_the_palm_centre() -> None:
    shape = hm.default_shape()
    poses = _poses(5, seed=14)
    joints = hm.forward_kinematics(poses, shape)
    as_stb = joints.copy()
    as_stb[:, 0] = poses[:, 0:3]  # joint 0 holds the palm centre, as in STB
    np.testing.assert_allclose(ik.wrist_from_palm_centre(as_stb), joints, atol=1e-15)


def test_initial_poses_are_exact_without_tilts() -> None:
    shape = hm.default_shape().scaled(1.05)
    poses = _poses(50, seed=15)
    start = ik.initial_poses(hm.forward_kinematics(poses, shape), shape)
    np.testing.assert_allclose(start[:, 7:], poses[:, 7:], atol=1e-9)
    np.testing.assert_allclose(quat_to_matrix(start[:, 3:7]), quat_to_matrix(poses[:, 3:7]), atol=1e-12)


def _dexycb_sequences(indices: list[int]) -> list[tuple[str, np.ndarray]]:
    root = _data_root() / "dexycb-grasps"
    if not (root / "dexycb_grasps.npz").exists():
        pytest.skip(f"DexYCB data not found under {root}")
    data = np.load(root / "dexycb_grasps.npz")
    with open(root / "index.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for i in indices:
        row = rows[i]
        a = int(row["first_frame"])
        b = a + int(row["frames"])
        j = data["joints"][a:b][data["valid"][a:b]].astype(np.float64)
        if row["side"] == "left":
            j = j * np.array([-1.0, 1.0, 1.0])
        out.append((row["side"], j))
    return out


@pytest.mark.realdata
def test_dexycb_sequences_fit_within_target() -> None:
    # Two train-subject sequences (subject-01 left, subject-04 right).
    for side, joints in _dexycb_sequences([0, 600]):
        shape = ik.calibrate_shape(joints)
        poses, residual = ik.fit_poses(joints, shape)
        assert residual.mean() < 3e-3, side
        assert np.percentile(residual, 95) < 5e-3, side
        assert np.all(poses[:, 7:] >= hm.POSE_LOWER[7:]) and np.all(poses[:, 7:] <= hm.POSE_UPPER[7:])


@pytest.mark.realdata
def test_dexycb_left_hand_needs_mirroring() -> None:
    (_, mirrored), = _dexycb_sequences([0])  # a left hand, mirrored by the loader
    raw = mirrored * np.array([-1.0, 1.0, 1.0])
    fit = [ik.fit_poses(j, ik.calibrate_shape(j))[1].mean() for j in (mirrored, raw)]
    assert fit[0] < 0.5 * fit[1]


@pytest.mark.realdata
def test_stb_fits_as_a_mirrored_hand() -> None:
    path = _data_root() / "stb-counting" / "stb_b1counting.npz"
    if not path.exists():
        pytest.skip(f"STB data not found at {path}")
    raw = np.load(path)["joints"].astype(np.float64)[::5]
    weights = np.ones(21)
    weights[0] = 0.0
    results = []
    for mirror in (1.0, -1.0):
        joints = ik.wrist_from_palm_centre(raw * np.array([mirror, 1.0, 1.0]))
        _, residual = ik.fit_poses(joints, ik.calibrate_shape(joints), weights=weights)
        results.append(residual.mean())
    # The sequence holds a left hand in this model's convention (see the report).
    assert results[1] < 2e-3 < results[0]


def test_degenerate_frames_are_invalid_and_ignored() -> None:
    shape = hm.default_shape()
    joints = hm.forward_kinematics(_poses(6, seed=5, margin=0.15), shape)
    bad = joints.copy()
    bad[1] = 0.0  # all zeros: no bone, no palm
    bad[3, 8] = bad[3, 7]  # one zero-length bone (index DIP -> tip)
    bad[4, [0, 5, 9, 13, 17]] = bad[4, 9]  # the palm collapsed to a point
    bad[5, 2] = np.nan
    np.testing.assert_array_equal(ik.valid_frames(bad), [True, False, True, False, False, False])
    assert np.all(ik.valid_frames(joints))
    # Calibration uses the valid frames only, and fitting leaves the others NaN.
    assert ik.calibrate_shape(bad) == ik.calibrate_shape(joints[[0, 2]])
    poses, residual = ik.fit_poses(bad, shape)
    assert np.all(np.isfinite(poses[[0, 2]])) and np.all(np.isnan(poses[[1, 3, 4, 5]]))
    assert np.all(np.isnan(residual[[1, 3, 4, 5]]))
    with pytest.raises(ValueError, match="valid frame"):
        ik.calibrate_shape(np.zeros((3, 21, 3)))
