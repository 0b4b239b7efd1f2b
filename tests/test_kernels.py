"""The compiled kernels (tracking.kernels) against their numpy references, and numba's disk cache.

Tolerances are the largest differences seen here times a margin of ten or more: joints agree
to ~4e-16 m, pixels to ~2e-13 px, Jacobians to ~1e-12 (px per unit) and ~2e-15 (m per unit),
increments to ~4e-16, log-likelihoods to ~1e-15 a keypoint: rounding only (the references compute
cos and sin through the half-angle tangent, the kernels through fdlibm's polynomials).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from support import random_poses

from handreplay.tracking import hand_model as hm
from handreplay.tracking import keypoint_fit as kf
from handreplay.tracking import kernels
from handreplay.tracking.camera import Camera
from handreplay.tracking.tracker import Observation

CAMERA = Camera(fx=600.0, fy=620.0, cx=300.0, cy=250.0)


def _poses(n: int, seed: int, unit: bool = False) -> np.ndarray:
    return random_poses(n, seed, unit, beyond=0.5)  # beyond the limits too: the kernels must not assume them


def _shape(tilted: bool) -> hm.HandShape:
    if not tilted:
        return hm.default_shape().scaled(1.07)
    d = hm.default_shape().to_arrays()
    d["joint_tilts"] = np.random.default_rng(3).normal(scale=0.2, size=(5, 2, 3))
    return hm.HandShape.from_arrays(d)


@pytest.mark.parametrize("tilted", [False, True])
def test_forward_kinematics_and_projection_match_numpy(tilted: bool) -> None:
    shape, poses = _shape(tilted), _poses(300, seed=1)
    X = hm.forward_kinematics(poses, shape)
    assert np.abs(X - hm.forward_kinematics_numpy(poses, shape)).max() < 1e-14
    uv = hm.project_keypoints(poses, CAMERA, shape)
    assert np.abs(uv - hm.project_keypoints_numpy(poses, CAMERA, shape)).max() < 1e-11
    # One pose and a batch run the same code: bit-identical.
    assert hm.forward_kinematics(poses[7], shape).tobytes() == X[7].tobytes()
    assert hm.project_keypoints(poses[2:4].reshape(1, 2, 27), CAMERA, shape).tobytes() == uv[2:4].tobytes()


@pytest.mark.parametrize("tilted", [False, True])
@pytest.mark.parametrize(
    "fn, reference, camera",
    [
        (hm.forward_kinematics_jacobian, hm.forward_kinematics_jacobian_numpy, False),
        (hm.forward_kinematics_jacobian_local, hm.forward_kinematics_jacobian_local_numpy, False),
        (hm.projected_jacobian, hm.projected_jacobian_numpy, True),
        (hm.projected_jacobian_local, hm.projected_jacobian_local_numpy, True),
    ],
)
def test_jacobians_match_numpy(tilted: bool, fn, reference, camera: bool) -> None:
    shape, poses = _shape(tilted), _poses(40, seed=2)
    args = (CAMERA, shape) if camera else (shape,)
    (Y, J), (Yr, Jr) = fn(poses, *args), reference(poses, *args)
    assert J.shape == Jr.shape and Y.shape == Yr.shape
    scale = 1e-11 if camera else 1e-14
    assert np.abs(Y - Yr).max() < scale
    assert np.abs(J - Jr).max() < 10 * scale
    # Single pose: same numbers as the batch's row.
    Y1, J1 = fn(poses[5], *args)
    assert J1.tobytes() == J[5].tobytes() and Y1.tobytes() == Y[5].tobytes()


def test_apply_increment_matches_numpy() -> None:
    poses = _poses(200, seed=4)
    delta = np.random.default_rng(5).normal(scale=0.3, size=(200, 26))
    delta[:20, 3:6] *= 1e-8  # rotations below the Taylor threshold of rotvec_to_quat
    delta[20:40, 3:6] *= 20.0  # several turns
    out = hm.apply_increment(poses, delta)
    assert np.abs(out - hm.apply_increment_numpy(poses, delta)).max() < 1e-14
    assert np.all(out[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:7], axis=1), 1.0, atol=1e-15)
    # Broadcasting: one pose, many increments, and the other way round.
    np.testing.assert_array_equal(hm.apply_increment(poses[0], delta[:3]), hm.apply_increment(np.tile(poses[0], (3, 1)), delta[:3]))
    np.testing.assert_array_equal(hm.apply_increment(poses[:3], delta[0]), hm.apply_increment(poses[:3], np.tile(delta[0], (3, 1))))
    with pytest.raises(ValueError):
        hm.apply_increment(poses, delta[:, :20])


@pytest.mark.parametrize("tilted", [False, True])
def test_likelihoods_match_numpy(tilted: bool) -> None:
    shape, poses = _shape(tilted), _poses(100, seed=6, unit=True)
    rng = np.random.default_rng(7)
    conf = rng.uniform(0.2, 1.0, 21)
    conf[[3, 8, 15]] = 0.0
    z = hm.project_keypoints(poses[0], CAMERA, shape) + rng.normal(scale=5.0, size=(21, 2))
    obs = Observation(z, conf)
    uv = hm.project_keypoints(poses, CAMERA, shape)
    ref = kf.log_likelihood_numpy(uv, obs, 3.0)
    # log(1 + e) instead of log1p(e): at most 1.1e-16 a keypoint.
    assert np.abs(kf.log_likelihood(uv, obs, 3.0) - ref).max() < 21 * 1.2e-16 * (1 + np.abs(ref).max())
    assert np.abs(kf.pose_log_likelihood(poses, obs, CAMERA, shape, 3.0) - ref).max() < 1e-12 * (1 + np.abs(ref).max())
    exact = Observation(uv[0], conf)  # e = 0: both are exactly 0
    assert kf.log_likelihood(uv[:1], exact, 3.0)[0] == 0.0
    assert kf.log_likelihood(uv[:4].reshape(2, 2, 21, 2), obs, 3.0).shape == (2, 2)


def test_sincos_is_within_an_ulp_of_libm() -> None:
    rng = np.random.default_rng(8)
    a = np.concatenate([rng.uniform(-4.0, 4.0, 20000), rng.uniform(-1e5, 1e5, 20000), rng.uniform(-1e12, 1e12, 100),
                        np.arange(-8, 9) * np.pi / 4, [0.0, -0.0, 1e-300, np.inf, -np.inf, np.nan]])
    c, s = np.empty_like(a), np.empty_like(a)
    kernels._sincos(a, c, s)
    ok = np.isfinite(a)
    with np.errstate(invalid="ignore"):
        refs = np.cos(a), np.sin(a)
    for mine, ref in zip((c, s), refs):
        assert np.all(np.isnan(mine[~ok]))
        # Within 1 ulp of the larger of the value and 1e-16 (sin near multiples of pi).
        ulp = np.spacing(np.maximum(np.abs(ref[ok]), 1e-16))
        assert np.max(np.abs(mine[ok] - ref[ok]) / ulp) <= 1.0


def _run(code: str, env: dict[str, str], cwd: Path) -> str:
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.slow
def test_kernels_cache_where_site_packages_is_read_only(tmp_path: Path) -> None:
    # A copy of the module whose __pycache__ cannot be a folder (a file of that name is in the
    # way), as in a read-only site-packages: numba falls back to its user-wide cache folder.
    # (Permissions cannot model it: the tests may run as root.)
    pkg = tmp_path / "site"
    pkg.mkdir()
    shutil.copy(Path(kernels.__file__), pkg / "kernels_copy.py")
    (pkg / "__pycache__").write_text("not a folder")
    code = ("import numpy as np, kernels_copy as k\n"
            "p = np.zeros((2, 27)); p[:, 3] = 1.0; out = np.empty((2, 27))\n"
            "k.apply_increment(p, np.full((2, 26), 0.1), out)\n"
            "st = k.apply_increment.stats\n"
            "print(sum(st.cache_hits.values()), sum(st.cache_misses.values()), st.cache_path, round(out[0, 3], 12))")
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(PYTHONPATH=str(pkg), XDG_CACHE_HOME=str(tmp_path / "cache"), PYTHONDONTWRITEBYTECODE="1")
    first = _run(code, env, tmp_path).split()
    second = _run(code, env, tmp_path).split()
    assert first[:2] == ["0", "1"] and second[:2] == ["1", "0"]
    assert first[2] == second[2] and first[2].startswith(str(tmp_path / "cache"))
    # No writable cache folder at all: the kernels still run, compiled in the process.
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    env.update(XDG_CACHE_HOME=str(blocker / "cache"))
    third = _run(code, env, tmp_path).split()
    assert third[0] == "0" and third[2] == "None" and third[3] == first[3]


def test_damped_step_solves_the_damped_normal_equations() -> None:
    rng = np.random.default_rng(9)
    n, p = 6, 9
    Jac = rng.normal(size=(n, 14, p))
    H = np.einsum("nri,nrj->nij", Jac, Jac)
    g = rng.normal(size=(n, p))
    mu = rng.uniform(1e-4, 1.0, n)
    scale = np.einsum("nii->ni", H) + 1e-9
    free = rng.uniform(size=(n, p)) > 0.3
    out = np.empty((n, p))
    kernels.damped_step(H, g, mu, free, scale, out)
    for k in range(n):
        f = free[k]
        A = H[k][np.ix_(f, f)] + np.diag(mu[k] * scale[k, f])
        np.testing.assert_allclose(out[k, f], np.linalg.solve(A, -g[k, f]), rtol=1e-10, atol=1e-12)
        assert np.all(out[k, ~f] == 0.0)
    # Undamped and singular: NaN steps (no trial is accepted), not an exception.
    H[0] = np.outer(Jac[0, 0], Jac[0, 0])
    kernels.damped_step(H, g, np.zeros(n), np.ones((n, p), dtype=bool), np.ones((n, p)), out)
    assert np.all(np.isnan(out[0]))


def test_normal_equations_match_numpy() -> None:
    from handreplay.tracking.levenberg_marquardt import normal_equations

    rng = np.random.default_rng(10)
    J, r = rng.normal(size=(4, 21, 2, 26)), rng.normal(size=(4, 21, 2))
    omega = rng.uniform(size=(4, 21)) * (rng.uniform(size=(4, 21)) > 0.3)
    g, H = normal_equations(J, r, omega)
    Jf = J.reshape(4, 42, 26)
    w = np.repeat(omega, 2, axis=1)
    np.testing.assert_allclose(H, np.einsum("nri,nr,nrj->nij", Jf, w, Jf), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g, np.einsum("nri,nr,nr->ni", Jf, w, r.reshape(4, 42)), rtol=1e-12, atol=1e-12)
