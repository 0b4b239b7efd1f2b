"""The compiled kernels (tracking.kernels) against their numpy references (tests/reference), and numba's disk cache.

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
from reference import hand_model as ref_hm
from reference import keypoint_fit as ref_kf
from reference import particle_filter as ref_pf
from reference import pose_prior as ref_pp
from reference import prior_fusion as ref_fusion
from support import random_poses

from handreplay.tracking import hand_model as hm
from handreplay.tracking import kernels
from handreplay.tracking import keypoint_fit as kf
from handreplay.tracking.camera import Camera
from handreplay.tracking.tracker import Observation

CAMERA = Camera(fx=600.0, fy=620.0, cx=300.0, cy=250.0)
ROOT = Path(__file__).resolve().parents[1]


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
    assert np.abs(X - ref_hm.forward_kinematics(poses, shape)).max() < 1e-14
    uv = hm.project_keypoints(poses, CAMERA, shape)
    assert np.abs(uv - ref_hm.project_keypoints(poses, CAMERA, shape)).max() < 1e-11
    # One pose and a batch run the same code: bit-identical.
    assert hm.forward_kinematics(poses[7], shape).tobytes() == X[7].tobytes()
    assert hm.project_keypoints(poses[2:4].reshape(1, 2, 27), CAMERA, shape).tobytes() == uv[2:4].tobytes()


@pytest.mark.parametrize("tilted", [False, True])
@pytest.mark.parametrize(
    "fn, reference, camera",
    [
        (hm.forward_kinematics_jacobian, ref_hm.forward_kinematics_jacobian, False),
        (hm.forward_kinematics_jacobian_local, ref_hm.forward_kinematics_jacobian_local, False),
        (hm.projected_jacobian, ref_hm.projected_jacobian, True),
        (hm.projected_jacobian_local, ref_hm.projected_jacobian_local, True),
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
    assert np.abs(out - ref_hm.apply_increment(poses, delta)).max() < 1e-14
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
    ref = ref_kf.log_likelihood(uv, obs, 3.0)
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
    kernels.trig.sincos(a, c, s)
    ok = np.isfinite(a)
    with np.errstate(invalid="ignore"):
        refs = np.cos(a), np.sin(a)
    for mine, ref in zip((c, s), refs):
        assert np.all(np.isnan(mine[~ok]))
        # Within 1 ulp of the larger of the value and 1e-16 (sin near multiples of pi).
        ulp = np.spacing(np.maximum(np.abs(ref[ok]), 1e-16))
        assert np.max(np.abs(mine[ok] - ref[ok]) / ulp) <= 1.0


def _subprocess_env(*paths: Path, **settings: str) -> dict[str, str]:
    """This process's environment without numba's settings, ``paths`` then this checkout on the path, and ``settings``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_")}
    env.update(PYTHONPATH=os.pathsep.join([*map(str, paths), str(ROOT)]), PYTHONDONTWRITEBYTECODE="1", **settings)
    return env


def _run(code: str, env: dict[str, str], cwd: Path) -> str:
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=cwd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.slow
def test_kernels_cache_where_site_packages_is_read_only(tmp_path: Path) -> None:
    # A copy of a kernel module whose __pycache__ cannot be a folder (a file of that name is in
    # the way), as in a read-only site-packages: numba falls back to its user-wide cache folder.
    # (Permissions cannot model it: the tests may run as root.) The copy imports the package's
    # other modules (jit, trig) from this checkout.
    pkg = tmp_path / "site"
    pkg.mkdir()
    shutil.copy(Path(kernels.hand.__file__), pkg / "kernels_copy.py")
    (pkg / "__pycache__").write_text("not a folder")
    code = ("import numpy as np, kernels_copy as k\n"
            "p = np.zeros((2, 27)); p[:, 3] = 1.0; out = np.empty((2, 27))\n"
            "k.apply_increment(p, np.full((2, 26), 0.1), out)\n"
            "st = k.apply_increment.stats\n"
            "print(sum(st.cache_hits.values()), sum(st.cache_misses.values()), st.cache_path, round(out[0, 3], 12))")
    env = _subprocess_env(pkg, XDG_CACHE_HOME=str(tmp_path / "cache"))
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


@pytest.mark.slow
def test_a_cached_kernel_is_stale_when_a_kernel_it_calls_from_another_module_changes(tmp_path: Path) -> None:
    # numba checks a cache against its own module's source only, yet a caller's machine code has
    # its callees compiled in: an edit of hand.chain must recompile the particle filter's kernels.
    site = tmp_path / "site"
    site.mkdir()
    callee = site / "callee.py"
    source = "from handreplay.tracking.kernels.jit import jit\n\n\n@jit\ndef one():\n    return {}\n"
    callee.write_text(source.format("1.0"))
    (site / "caller.py").write_text("from callee import one\n\nfrom handreplay.tracking.kernels.jit import jit\n\n\n"
                                    "@jit\ndef two():\n    return one() + 1.0\n")
    code = ("import caller\n"
            "value = caller.two()\n"
            "st = caller.two.stats\n"
            "print(value, sum(st.cache_hits.values()), sum(st.cache_misses.values()))")
    env = _subprocess_env(site, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    assert _run(code, env, tmp_path).split() == ["2.0", "0", "1"]  # compiled and cached
    assert _run(code, env, tmp_path).split() == ["2.0", "1", "0"]  # loaded
    callee.write_text(source.format("5.0"))
    assert _run(code, env, tmp_path).split() == ["6.0", "0", "1"]  # the caller is compiled again


def test_importing_the_trackers_neither_imports_numba_nor_compiles() -> None:
    # Every recording imports the hand model: numba (and a kernel module) load on the first kernel
    # call, and a kernel compiles on its own first call, never at import.
    code = ("import sys\n"
            "import handreplay.tracking.lm_tracker, handreplay.tracking.particle_filter\n"
            "print('numba' in sys.modules)\n"
            "from handreplay.tracking import kernels\n"
            "from numba.core.registry import CPUDispatcher\n"
            "modules = [getattr(kernels, name) for name in kernels.MODULES]\n"
            "found = {id(k): k for m in modules for k in vars(m).values() if isinstance(k, CPUDispatcher)}\n"
            "print(len(found), sum(len(k.signatures) for k in found.values()))")
    before, after = _run(code, _subprocess_env(), ROOT).splitlines()
    assert before == "False"
    n_kernels, n_compiled = map(int, after.split())
    assert n_kernels > 0 and n_compiled == 0  # every kernel module is loaded, none of its kernels compiled


@pytest.mark.slow
def test_a_run_compiles_each_kernel_for_one_signature(tmp_path: Path) -> None:
    # numba specialises a kernel on the literal value of a constant its caller passes (`chain(..., False, ...)`
    # compiles a second `chain` for Literal[bool](False)): each such copy is a whole compile of the kernel and its
    # callees, 8 of pf's 33 s before the callers passed `bool(False)`. Every tracker's run, one camera and two,
    # must leave each kernel with one signature.
    code = ("import sys\n"
            "from handreplay.recorder.cli import main as recorder\n"
            "from handreplay.replay.cli import main as replay\n"
            "out = sys.argv[1]\n"
            "assert recorder(['synth', '--actions', 'tripod', '--free-frames', '5,8', '--cameras', '2',\n"
            "                 '--out', out + '/two.mcap']) == 0\n"
            "for tracker in ('pf', 'lm', 'pf-free', 'lm-free', 'pf-thesis', 'lm-thesis'):\n"
            "    for cameras in ('1', '2'):\n"
            "        assert replay(['run', out + '/two.mcap', '--tracker', tracker, '--frames', '0:6', '--no-rrd',\n"
            "                       '--cameras', cameras, '--out', f'{out}/{tracker}-{cameras}.run.mcap']) == 0\n"
            "from handreplay.tracking import kernels\n"
            "from numba.core.registry import CPUDispatcher\n"
            "modules = [getattr(kernels, name) for name in kernels.MODULES]\n"
            "found = {id(k): k for m in modules for k in vars(m).values() if isinstance(k, CPUDispatcher)}\n"
            "print('RESULT', sum(1 for k in found.values() if k.signatures), "
            "sorted(f'{k.__name__}:{len(k.signatures)}' for k in found.values() if len(k.signatures) > 1))")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=_subprocess_env(), cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    compiled, repeated = out.stdout.strip().splitlines()[-1].removeprefix("RESULT ").split(" ", 1)
    assert int(compiled) > 10 and repeated == "[]"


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
    kernels.least_squares.damped_step(H, g, mu, free, scale, out)
    for k in range(n):
        f = free[k]
        A = H[k][np.ix_(f, f)] + np.diag(mu[k] * scale[k, f])
        np.testing.assert_allclose(out[k, f], np.linalg.solve(A, -g[k, f]), rtol=1e-10, atol=1e-12)
        assert np.all(out[k, ~f] == 0.0)
    # Undamped and singular: NaN steps (no trial is accepted), not an exception.
    H[0] = np.outer(Jac[0, 0], Jac[0, 0])
    kernels.least_squares.damped_step(H, g, np.zeros(n), np.ones((n, p), dtype=bool), np.ones((n, p)), out)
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


def _stacked_models(seed: int = 11):
    """Three random motion models (q = 2, 3, 1; 12, 9, 12 frames) stacked as the particle filter stacks them."""
    from handreplay.tracking.motion_model import MotionModel

    rng = np.random.default_rng(seed)
    models = [MotionModel(rng.normal(size=(f, 20)), rng.normal(scale=0.3, size=(q, f, 20)), 0.01)
              for q, f in ((2, 12), (3, 9), (1, 12))]
    q, F = 3, 12
    table = np.zeros((4, F, 20, 1 + q))
    n_frames = np.full(4, 2)
    for k, m in enumerate(models, start=1):
        table[k, : m.n_frames, :, 0] = m.mean
        table[k, : m.n_frames, :, 1 : 1 + m.n_components] = np.moveaxis(m.eigenposes, 0, -1)
        n_frames[k] = m.n_frames
    return models, np.ascontiguousarray(table.reshape(4 * F, -1)), n_frames, F, q


def test_action_pose_is_the_motion_models_pose() -> None:
    models, rows, n_frames, F, q = _stacked_models()
    rng = np.random.default_rng(12)
    mid = rng.integers(1, 4, 50)
    mu = np.concatenate([rng.uniform(-0.1, 1.1, 47), [0.0, 1.0, 0.5]])
    a = rng.normal(size=(50, q))
    out = np.empty((50, 20))
    kernels.motion.action_pose(rows, n_frames, F, mid, mu, a, out)
    for i in range(50):
        m = models[mid[i] - 1]
        np.testing.assert_allclose(out[i], m.pose(mu[i], a[i, : m.n_components]), atol=1e-13)


def test_model_log_mass_is_a_logsumexp_per_model() -> None:
    from scipy.special import logsumexp

    rng = np.random.default_rng(13)
    logw = rng.normal(scale=30.0, size=300)
    mid = rng.choice([0, 1, 3], size=300)  # model 2 has no particle
    wn = np.empty(300)
    mass = kernels.particle.model_log_mass(logw, mid, 4, wn)
    for m in range(4):
        sel = mid == m
        if sel.any():
            np.testing.assert_allclose(mass[m], logsumexp(logw[sel]), rtol=1e-14)
            np.testing.assert_allclose(wn[sel], np.exp(logw[sel] - logsumexp(logw[sel])), rtol=1e-12, atol=1e-300)
        else:
            assert mass[m] == -np.inf


def test_pf_dynamics_matches_numpy() -> None:
    models, rows, n_frames, F, q = _stacked_models()
    rng = np.random.default_rng(14)
    n = 200
    x = ref_hm.apply_increment(random_poses(n, 15, unit=True), np.zeros(26))
    mid = rng.choice(4, size=n, p=[0.5, 0.2, 0.2, 0.1])
    mu = np.where(mid > 0, rng.uniform(0.0, 0.95, n), 0.0)
    mu_prev, rate = mu.copy(), rng.uniform(0.02, 0.05, n)
    a = np.where(mid[:, None] > 0, rng.normal(size=(n, q)), 0.0)
    for k, m in enumerate(models, start=1):
        a[mid == k, m.n_components :] = 0.0
    entered = (mid > 0) & (rng.uniform(size=n) < 0.2)
    n_free = int(np.sum(mid == 0))
    e = rng.standard_normal(n * 6 + n_free * 20 + (n - n_free) * (1 + q))
    shift = rng.normal(scale=0.01, size=(4, 26))
    sd = np.array([0.003] * 3 + [0.03] * 3)
    args = (0.04, 1 / 27, 0.35, 0.05, 0.1)
    ref = ref_pf.dynamics(x, mid, mu, mu_prev, rate, a, entered, e, shift, sd, *args, models, q)
    out = np.empty_like(x)
    mu_k, rate_k, a_k = mu.copy(), rate.copy(), a.copy()
    kernels.particle.pf_dynamics(x, mid, mu_k, mu_prev, rate_k, a_k, entered, e, shift, sd, *args,
                                 hm.POSE_LOWER[7:].copy(), hm.POSE_UPPER[7:].copy(), rows, n_frames, F, out)
    np.testing.assert_allclose(out, ref[0], atol=1e-13)
    np.testing.assert_allclose(mu_k, ref[1], atol=1e-15)
    np.testing.assert_allclose(rate_k, ref[2], rtol=1e-14)
    np.testing.assert_allclose(a_k, ref[3], atol=1e-15)


# --------------------------------------------------------------------------- pose-prior filter
# The compiled pieces of pose_prior.PoseFilter / VarianceFactor / GaussMarkov.transition and of
# prior_fusion.PriorFusion against their numpy references, on random SPD matrices. Differences are
# rounding (LU in another summation order than LAPACK's): ~1e-15 relative, asserted at 1e-11.


def _spd(rng: np.random.Generator, d: int, scale: float) -> np.ndarray:
    B = rng.standard_normal((d, d))
    return scale * (B @ B.T / d + 0.1 * np.eye(d))


def _pose_prior(rng: np.random.Generator):
    from handreplay.tracking.pose_prior import GaussMarkov, PosePrior

    C = _spd(rng, 20, 0.05)
    Q = 0.01 * C + _spd(rng, 20, 1e-4)
    mean = 0.5 * (hm.POSE_LOWER[7:] + hm.POSE_UPPER[7:])
    return PosePrior(GaussMarkov(mean, C, Q), _spd(rng, 6, 1e-5), _spd(rng, 6, 1e-6))


def _close(a, b, tol: float = 1e-11) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= tol * max(1.0, float(np.abs(b).max()))


def test_gauss_markov_transition_matches_numpy() -> None:
    from handreplay.tracking.pose_prior import GaussMarkov

    rng = np.random.default_rng(20)
    gm = _pose_prior(rng).angles
    for _ in range(20):
        C = _spd(rng, 20, 0.05)
        (A, S), (Ar, Sr) = gm.transition(C), gm.transition_numpy(C)
        _close(A, Ar)
        _close(S, Sr, 1e-13)
        np.testing.assert_array_equal(S, S.T)
    # Changes larger than the spread: S has negative eigenvalues, clipped to 0 on both paths.
    big = GaussMarkov(np.zeros(20), 0.01 * np.eye(20) + 1e-3, np.eye(20))
    C = _spd(rng, 20, 0.01)
    (A, S), (Ar, Sr) = big.transition(C), big.transition_numpy(C)
    assert np.linalg.eigvalsh(Sr).min() > -1e-12
    _close(A, Ar)
    _close(S, Sr)


def test_effective_parameters_match_numpy() -> None:
    from handreplay.tracking.pose_prior import VarianceFactor, effective_parameters_numpy

    rng = np.random.default_rng(21)
    for rows in (60, 20, 0):  # full rank, rank deficient (hidden fingers), no data
        J = rng.standard_normal((rows, 26))
        J[:, 10:14] = 0.0
        H, p = J.T @ J, rng.uniform(0.1, 10.0, 26)
        vf = VarianceFactor(p)
        vf.update(H, 1.0, rows + 30)
        assert abs(vf.p_eff - effective_parameters_numpy(H, p)) < 1e-12 * 26
    with pytest.raises(np.linalg.LinAlgError):  # singular: as numpy has it
        VarianceFactor(np.zeros(26)).update(np.zeros((26, 26)), 1.0, 40)


@pytest.mark.parametrize("motion", ["fit", "random-walk", "constant-velocity"])
def test_pose_filter_kernels_match_numpy(motion: str) -> None:
    """predict / _update / the re-linearisation gate, compiled and numpy, run side by side over frames
    with changing regimes and data that pin some coordinates and leave others (hidden fingers) free."""
    from handreplay.tracking.pose_prior import PoseFilter, Regime

    rng = np.random.default_rng(22)
    prior = _pose_prior(rng)
    compiled_f, reference = PoseFilter(prior, motion), PoseFilter(prior, motion)
    pose = hm.neutral_pose()
    pose[7:] = prior.angles.mean
    for t in range(12):
        J = rng.standard_normal((40, 26)) * rng.uniform(1.0, 300.0, 26)
        J[:, 6 + 4 * (t % 5): 10 + 4 * (t % 5)] = 0.0  # a hidden finger
        H, g, s2 = J.T @ J, rng.standard_normal(26) * 10.0, float(rng.uniform(0.5, 3.0))
        fit = hm.apply_increment(pose, 0.05 * rng.standard_normal(26))
        regime = None if t % 3 == 0 else Regime(prior.angles.mean + 0.1 * rng.standard_normal(20), _spd(rng, 20, 0.05))
        if t == 0:
            a, b = compiled_f.start(fit, H, g, s2, regime), reference.start(fit, H, g, s2, regime)
        else:
            (p, P, F, v), (pr, Pr, Fr, vr) = compiled_f.predict(regime), ref_pp.predict(reference, regime)
            for x, y in ((p, pr), (P, Pr), (F, Fr), (v, vr)):
                _close(x, y)
            np.testing.assert_array_equal(P, P.T)
            for f in (compiled_f, reference):
                f._regime = regime or prior.angles.regime()
            a = compiled_f._update(p, P, F, v, fit, H, g, s2)
            b = reference._update_numpy(pr, Pr, Fr, vr, fit, H, g, s2)
        for field in ("predicted_pose", "predicted_cov", "pose", "cov", "transition", "predicted_velocity", "velocity"):
            _close(getattr(a, field), getattr(b, field))
        assert a.restart == b.restart == (t in (0, 8))  # started, relocated
        np.testing.assert_array_equal(a.cov, a.cov.T)
        assert np.all(a.pose[7:] >= hm.POSE_LOWER[7:]) and np.all(a.pose[7:] <= hm.POSE_UPPER[7:])
        gate = ref_pp.gate(compiled_f, a.pose, fit, H)
        assert abs(kernels.pose_filter.filter_gate(a.pose, fit, H, compiled_f._code) - gate) <= 1e-11 * max(1.0, gate)
        pose = a.pose
        if t == 7:
            for f in (compiled_f, reference):
                f.relocate(fit)


def test_pose_filter_singular_update_raises_as_numpy() -> None:
    from handreplay.tracking.pose_prior import PoseFilter

    f = PoseFilter(_pose_prior(np.random.default_rng(23)), "random-walk")
    pose = hm.neutral_pose()
    with pytest.raises(np.linalg.LinAlgError):  # I + P H = 0
        f._update(pose, -np.eye(26), np.eye(26), np.zeros(6), pose, np.eye(26), np.zeros(26), 1.0)


def test_pose_difference_matches_the_scalar_and_batch_references() -> None:
    from handreplay.tracking import pose_prior as ap

    rng = np.random.default_rng(24)
    b = _poses(50, seed=25, unit=True)
    d = 0.5 * rng.standard_normal((50, 26))
    d[:10, 3:6] *= 1e-11  # below the small-angle threshold
    a = hm.apply_increment(b, d)
    a[20:30, 3:7] *= -1.0  # the same rotations, quaternions of the other sign
    batch = ap.pose_difference(a, b)
    for i in range(50):
        one = ap.pose_difference(a[i], b[i])
        _close(one, ap._pose_difference_1(a[i], b[i]), 1e-14)
        _close(one, batch[i], 1e-12)
    _close(batch, d, 1e-9)


def test_fusion_mixture_matches_numpy() -> None:
    from handreplay.formats.priors_file import load_priors
    from handreplay.tracking.prior_fusion import PriorFusion

    priors = load_priors(Path(__file__).resolve().parents[1] / "recordings" / "priors.npz")
    fusion = PriorFusion(priors.pose_prior(), priors.models(), prior_precision=np.ones(26))
    K = len(fusion.models)
    rng = np.random.default_rng(26)
    for trial in range(30):
        phase = rng.uniform(-0.2, 1.2, K)
        phase[trial % K] = [0.0, 1.0, 0.5][trial % 3]  # segment ends and clipping
        w = rng.random(K + 1)
        w[rng.random(K + 1) < 0.3] = 0.0
        if not w.any():
            w[0] = 1.0
        got, want = fusion._mixture(phase, w), ref_fusion.mixture(fusion, phase, w)
        _close(got.mean, want.mean, 1e-13)
        _close(got.cov, want.cov, 1e-13)
        np.testing.assert_array_equal(got.cov, got.cov.T)


@pytest.mark.parametrize("tilted", [False, True])
def test_pf_refine_matches_numpy(tilted: bool) -> None:
    """``ParticleFilter._refine`` (kernels.particle.pf_refine, pf_refine_terms) against its reference (the LM core)."""
    from handreplay.tracking.particle_filter import ParticleFilter

    shape = _shape(tilted)
    rng = np.random.default_rng(27)
    truth = random_poses(6, seed=28, unit=True)
    for trial, (iterations, m) in enumerate([(3, 2), (3, 1), (1, 3), (0, 2), (5, 2), (3, 2)]):
        uv = hm.project_keypoints(truth[trial], CAMERA, shape) + rng.normal(scale=2.0, size=(21, 2))
        conf = rng.uniform(0.2, 1.0, 21)
        conf[rng.random(21) < 0.3] = 0.0  # hidden keypoints
        obs = Observation(keypoints=uv, confidence=conf)
        vis = np.flatnonzero(obs.visible)
        scale = np.repeat(conf[vis] ** 1.5 / 3.0, 2)
        z = uv[vis].ravel()
        P0 = rng.uniform(0.1, 50.0, 26)
        starts = hm.apply_increment(np.broadcast_to(truth[trial], (m, 27)), 0.1 * rng.standard_normal((m, 26)))
        if trial == 5:
            starts[:, 7:] = hm.POSE_UPPER[7:] + 0.2  # beyond the limits: the steps clip
        pf = ParticleFilter(CAMERA, shape, None, np.random.default_rng(0), filter_refine=iterations)
        got = pf._refine(starts, vis, scale, z, P0)
        x, cost, g, H, rr = ref_pf.refine(starts, CAMERA, shape, vis, scale, z, P0, iterations)
        for i, (c, xi, Hi, gi, r) in enumerate(got):  # seen: 7e-15, 2e-14, 8e-12, 5e-15, 5e-14 (relative)
            _close(xi, x[i], 1e-13)
            _close(c, cost[i], 1e-12)
            _close(gi, g[i], 1e-10)  # near the optimum g = J^T r is a sum of terms that cancel
            _close(Hi, H[i], 1e-13)
            _close(r, rr[i], 1e-12)
            np.testing.assert_array_equal(Hi, Hi.T)


@pytest.mark.slow
def test_a_compile_is_counted_and_announced_and_a_cache_load_is_neither(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "one_kernel.py").write_text("from handreplay.tracking.kernels.jit import jit\n\n\n"
                                        "@jit\ndef add(x):\n    return x + 1.0\n")
    code = ("import one_kernel\n"
            "from handreplay.tracking.kernels import jit\n"
            "before = jit.uncached_kernels()\n"
            "heard = []\n"
            "with jit.on_compile(lambda: heard.append(jit.compile_seconds())):\n"
            "    value = one_kernel.add(1.0)\n"
            "print(before, jit.uncached_kernels(), len(heard), heard and heard[0], jit.compile_seconds() > 0, value)")
    env = _subprocess_env(site, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    # First process: one kernel to compile, announced once, before its clock started; then it counts.
    assert _run(code, env, site).split() == ["1", "0", "1", "0.0", "True", "2.0"]
    # Second process: loaded from the disk cache: nothing to announce, no compile time.
    assert _run(code, env, site).split() == ["0", "0", "0", "[]", "False", "2.0"]
