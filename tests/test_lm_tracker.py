"""The Levenberg-Marquardt trackers ``lm`` and ``lm-free`` (tracking/lm_tracker.py)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.tracking.hand_model import forward_kinematics, project_keypoints
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.tracker import MODEL_FREE, Observation

ROOT = Path(__file__).resolve().parents[1]
POSE = load_priors(ROOT / "recordings" / "priors.npz").pose_prior()
INDEX = np.arange(5, 9)


@pytest.fixture(scope="module")
def demo():
    return read_recording(ROOT / "recordings" / "demo.mcap")


@pytest.fixture(scope="module")
def models():
    return load_priors(ROOT / "recordings" / "priors.npz").models()


def _track(tracker: LMTracker, keypoints: np.ndarray, hidden: np.ndarray | None = None) -> list:
    obs = [Observation.from_array(keypoints[i], None if hidden is None else hidden[i]) for i in range(len(keypoints))]
    return [tracker.start(obs[0])] + [tracker.step(o) for o in obs[1:]]


def _exact_keypoints(rec, frames: slice) -> np.ndarray:
    kp = np.ones((rec.poses[frames].shape[0], 21, 3))
    kp[..., :2] = project_keypoints(rec.poses[frames], rec.camera, rec.shape)
    return kp


def _fd_check(residuals, jacobian, x: np.ndarray) -> None:
    J = jacobian(x)
    eps = 1e-6
    fd = np.stack([(residuals(x + eps * e) - residuals(x - eps * e)) / (2 * eps) for e in np.eye(len(x))], axis=1)
    assert J.shape == fd.shape
    np.testing.assert_allclose(J, fd, atol=1e-4 * max(1.0, np.abs(fd).max()))


def _capture_problems(monkeypatch, tracker: LMTracker, demo, frames=(70, 71)) -> tuple[list, list]:
    """The free fits' (residuals, jacobian, x0) and the action batches' (x0, cost, model, fixed) of two frames."""
    import handreplay.tracking.lm_tracker as lm

    free, actions = [], []
    solve = tracker._solve

    def spy_solve(residuals, jacobian, x0, max_nfev, x_scale):
        free.append((residuals, jacobian, x0))
        return solve(residuals, jacobian, x0, max_nfev, x_scale)

    real = lm.levenberg_marquardt

    def spy_core(x0, cost, model, step, **kwargs):
        if x0.shape[1] != 26:
            actions.append((x0.copy(), cost, model, kwargs.get("fixed")))
        return real(x0, cost, model, step, **kwargs)

    tracker._solve = spy_solve  # type: ignore[method-assign]
    monkeypatch.setattr(lm, "levenberg_marquardt", spy_core)
    tracker.start(Observation.from_array(demo.keypoints[frames[0]]))
    hidden = np.zeros(21, dtype=bool)
    hidden[INDEX] = True
    for f in frames[1:]:
        tracker.step(Observation.from_array(demo.keypoints[f], hidden))
    return free, actions


@pytest.mark.parametrize("action_data", ["linearised", "keypoints"])
def test_jacobians_match_finite_differences(demo, models, action_data, monkeypatch):
    tracker = LMTracker(demo.camera, demo.shape, models, pose_prior=POSE, action_data=action_data)
    free, actions = _capture_problems(monkeypatch, tracker, demo)
    rng = np.random.default_rng(0)
    assert len(free) >= 2 and len(actions) == 2
    for residuals, jacobian, x0 in free:
        _fd_check(residuals, jacobian, x0 + 0.02 * rng.standard_normal(len(x0)))
    for x0, cost, model, fixed in actions:
        # The gradient of each action's objective (one row per model), against central differences.
        x = x0 + 0.02 * rng.standard_normal(x0.shape) * ~fixed
        x[:, 6] = 0.3 + 0.01 * rng.random(len(x))  # keep the phase inside one interpolation segment
        rows = np.arange(len(x))
        g, H = model(x, rows)
        eps = 1e-6
        fd = np.stack([(cost(x + eps * e, rows) - cost(x - eps * e, rows)) / (2 * eps)
                       for e in np.eye(x.shape[1])], axis=1)
        np.testing.assert_allclose(g[~fixed], fd[~fixed], atol=1e-4 * max(1.0, np.abs(fd).max()))
        assert np.all(np.linalg.eigvalsh(H) > 0.0)  # Gauss-Newton Hessians with a positive prior


def test_fits_reach_scipys_optimum(demo, models, monkeypatch):
    """The batched action solve reaches the optimum scipy finds for the same objectives, converged: each
    action's against BFGS started at our solution (no lower point nearby, cost within 1e-10 relative, x
    within 1e-5) where the objective is smooth there (not with the phase on a sample phase, where
    pose_k(mu) has a kink, which stalls any derivative-based solver)."""
    from scipy.optimize import minimize

    tracker = LMTracker(demo.camera, demo.shape, models, pose_prior=POSE, max_nfev_free=200, max_nfev_action=200,
                        tolerance=1e-14)
    _, actions = _capture_problems(monkeypatch, tracker, demo, frames=(70, 71, 200))
    from handreplay.tracking.levenberg_marquardt import levenberg_marquardt

    compared = kinks = 0
    for x0, cost, model, fixed in list(actions):
        sol = levenberg_marquardt(x0, cost, lambda x, rows: model(x, rows)[:2], lambda x, d, rows: x + d,
                                  damping=lm_damping(), max_iterations=300, ftol=1e-15, fixed=fixed)
        for j in range(len(x0)):
            free_vars = ~fixed[j]

            def f(v, j=j):
                x = x0[j].copy()
                x[free_vars] = v
                return float(cost(x[None], np.array([j]))[0])

            def grad(v, j=j):
                x = x0[j].copy()
                x[free_vars] = v
                return model(x[None], np.array([j]))[0][0][free_vars]

            s = sol.x[j][6] * (next(iter(models.values())).n_frames - 1)
            if abs(s - round(s)) < 1e-6:
                kinks += 1  # pose_k is piecewise linear in mu: at a sample phase the objective has a kink
                continue
            compared += 1
            ref = minimize(f, sol.x[j][free_vars], jac=grad, method="BFGS", options={"gtol": 1e-10}).x
            # scipy, started at our solution, finds no lower point nearby: the same optimum.
            assert f(sol.x[j][free_vars]) <= f(ref) * (1 + 1e-10) + 1e-12
            np.testing.assert_allclose(sol.x[j][free_vars], ref, atol=1e-5)
    assert compared >= 4 * kinks and compared >= 10


def lm_damping():
    from handreplay.tracking.lm_tracker import _DAMPING

    return _DAMPING


def test_free_fit_restarts_a_finger_pinned_beyond_its_limits(demo):
    """Demo frame 376: from the thumb pinned at its lower limits (where the unclipped optimum
    lies beyond the limits, a mirror of the true thumb) the fit restarts the thumb and recovers it."""
    from handreplay.tracking.hand_model import POSE_LOWER

    t = 376
    kp = _exact_keypoints(demo, slice(t, t + 1))[0]
    for restart_px, recovers in ((8.0, True), (1e6, False)):
        tracker = LMTracker(demo.camera, demo.shape, restart_px=restart_px)
        tracker.start(Observation.from_array(kp))
        pose = demo.poses[t].copy()
        pose[7:11] = POSE_LOWER[7:11]
        tracker._pose = pose
        est = tracker.step(Observation.from_array(kp))
        err = np.abs(est.pose[7:11] - demo.poses[t, 7:11]).max()
        assert (err < 0.1) == recovers, err


def test_free_fit_recovers_ground_truth_from_exact_keypoints(demo):
    frames = slice(60, 120)
    est = _track(LMTracker(demo.camera, demo.shape), _exact_keypoints(demo, frames))
    J = np.array([e.joints for e in est])
    G = demo.joints[frames]
    aligned = np.linalg.norm((J - J[:, :1]) - (G - G[:, :1]), axis=-1).mean(axis=1) * 1000
    assert np.median(aligned[10:]) < 3.0
    px = np.linalg.norm(np.array([e.keypoints for e in est]) - project_keypoints(demo.poses[frames], demo.camera,
                                                                                 demo.shape), axis=-1)
    assert px[10:].mean() < 0.5


def test_hidden_finger_follows_the_prior_or_the_previous_solution(demo, models):
    """lm-free keeps hidden angles at the previous solution; lm keeps them near its model's prediction."""
    kp = demo.keypoints[60:100]
    hidden = np.zeros((len(kp), 21), dtype=bool)
    hidden[25:, INDEX] = True
    free = _track(LMTracker(demo.camera, demo.shape), kp, hidden)
    idx = slice(7 + 4, 7 + 8)  # the index finger's four angles
    # Without data the temporal term is the only pull: the angles stay where they were.
    for k in range(26, len(kp)):
        np.testing.assert_allclose(free[k].pose[idx], free[k - 1].pose[idx], atol=1e-3)
    lm = _track(LMTracker(demo.camera, demo.shape, models, pose_prior=POSE), kp, hidden)
    for e in lm[27:]:
        if e.model == MODEL_FREE:
            continue
        fit = e.fits[e.model]
        model = models[e.model]
        predicted = model.pose(fit.phase, fit.latent)[4:8]
        # The hidden angles are the model's plus a decaying deviation, so they move with the phase.
        assert np.abs(fit.pose[idx] - predicted).max() < 0.35
    moved = [np.abs(lm[k].pose[idx] - lm[26].pose[idx]).max() for k in range(27, len(kp)) if lm[k].model != MODEL_FREE]
    assert moved and max(moved) > 0.02


def test_deterministic(demo, models):
    kp = demo.keypoints[60:90]
    a = _track(LMTracker(demo.camera, demo.shape, models, pose_prior=POSE), kp)
    b = _track(LMTracker(demo.camera, demo.shape, models, pose_prior=POSE), kp)
    for x, y in zip(a, b):
        assert x.pose.tobytes() == y.pose.tobytes() and x.decision == y.decision
        assert all(x.fits[k].pose.tobytes() == y.fits[k].pose.tobytes() for k in x.fits)


@pytest.fixture(scope="module")
def demo_run(demo, models):
    frames = slice(200, 400)  # four executions: precision_pinch, lateral_key, tripod, spherical
    tracker = LMTracker(demo.camera, demo.shape, models, pose_prior=POSE)
    return tracker, _track(tracker, demo.keypoints[frames]), np.array(demo.labels[frames])


def test_estimate_carries_every_fit_and_its_evidence(demo_run, models):
    tracker, est, _ = demo_run
    assert tracker.model_names == (MODEL_FREE, *models) and tracker.name == "lm"
    for e in est:
        assert set(e.fits) == set(tracker.model_names) == set(e.decision.log_evidence)
        assert np.allclose(e.joints, forward_kinematics(e.pose, tracker.shape))
        # prior="filter": every frame's estimate is the learnt prior's filter step, whatever the decision
        assert e.prior_step is not None and e.pose.tobytes() == e.prior_step.pose.tobytes()
        if e.model != MODEL_FREE:
            assert e.phase == e.fits[e.model].phase and e.latent.shape == (models[e.model].n_components,)
        else:
            assert np.isnan(e.phase) and e.latent.size == 0


def test_phase_never_decreases_within_an_execution(demo_run):
    _, est, _ = demo_run
    for prev, cur in itertools.pairwise(est):
        if cur.model != MODEL_FREE and cur.model == prev.model:
            assert cur.phase >= prev.phase


def test_recognises_demo_actions(demo_run):
    """Far above chance (1 in 5): the decision names the labelled action on many action frames."""
    _, est, labels = demo_run
    decided = np.array([e.model for e in est])
    action = labels != MODEL_FREE
    assert np.mean(decided[action] == labels[action]) > 0.4
    assert np.mean(decided[~action] == MODEL_FREE) > 0.6


def test_lm_free_is_the_prior_free_baseline(demo):
    tracker = LMTracker(demo.camera, demo.shape)
    assert tracker.name == "lm-free" and tracker.model_names == (MODEL_FREE,)
    settings = tracker.settings()
    assert settings["confidence_power"] == 3.0 and settings["models"] == []
    est = _track(tracker, demo.keypoints[:5])
    assert all(e.model == MODEL_FREE and set(e.fits) == {MODEL_FREE} for e in est)


@pytest.mark.parametrize("bad", [{"sigma_px": 0.0}, {"sigma_angle": -1.0}, {"latent_forgetting": 1.5},
                                 {"deviation_decay": -0.1}, {"max_nfev_free": 0}, {"action_data": "exact"},
                                 {"phase_rate": 1.0}, {"candidate_reset_margin": -1.0}, {"restart_px": 0.0},
                                 {"confidence_power": float("nan")}])
def test_bad_settings_raise(demo, bad):
    with pytest.raises(ValueError):
        LMTracker(demo.camera, demo.shape, **bad)


def test_step_before_start_raises(demo):
    with pytest.raises(RuntimeError):
        LMTracker(demo.camera, demo.shape).step(Observation.from_array(demo.keypoints[0]))


def test_free_fit_is_lm_free_and_fusion_keeps_it_where_keypoints_are_seen(demo, models, demo_run):
    """lm's free fit is lm-free's bit for bit; with every keypoint seen, the fused estimate of an
    action frame stays within a small tolerance of lm-free's (the data wins)."""
    _, est, _ = demo_run
    free = _track(LMTracker(demo.camera, demo.shape), demo.keypoints[200:400])
    G = demo.joints[200:400]
    action = [t for t, e in enumerate(est) if e.model != MODEL_FREE]
    assert len(action) > 20
    for e, f in zip(est, free):
        assert e.fits[MODEL_FREE].pose.tobytes() == f.pose.tobytes()

    def aligned(e, t):
        return np.linalg.norm((e.joints - e.joints[0]) - (G[t] - G[t, 0]), axis=-1).mean() * 1000

    lm_err = np.mean([aligned(est[t], t) for t in action])
    free_err = np.mean([aligned(free[t], t) for t in action])
    assert lm_err < 1.05 * free_err, (lm_err, free_err)


def test_thesis_estimate_of_free_frames_is_the_free_fit(demo, models):
    """prior="thesis": the estimate of a free frame is the free fit itself (the prior acts only in actions)."""
    est = _track(LMTracker(demo.camera, demo.shape, models, prior="thesis"), demo.keypoints[200:260])
    assert any(e.model == MODEL_FREE for e in est)
    for e in est:
        assert e.prior_step is None
        if e.model == MODEL_FREE:
            assert e.pose.tobytes() == e.fits[MODEL_FREE].pose.tobytes()


@pytest.mark.slow
def test_filter_predicts_a_hidden_finger_from_the_other_fingers(demo, models):
    """The index finger hidden for 15 frames of demo free motion and grasps: the filter's estimate of its
    keypoints is closer to the truth than lm-free's carried-forward angles, and the same prior with its
    covariances cut to their diagonals (no correlations between fingers) loses most of that gain."""
    from dataclasses import replace

    from handreplay.tracking.pose_prior import GaussMarkov

    kp = demo.keypoints[200:400]
    hidden = np.zeros((len(kp), 21), dtype=bool)
    for start in range(10, 190, 30):
        hidden[start:start + 15, INDEX] = True
    G = demo.joints[200:400]
    diag = replace(POSE, angles=GaussMarkov(POSE.angles.mean, np.diag(np.diag(POSE.angles.cov)),
                                            np.diag(np.diag(POSE.angles.change_cov))))

    def err(tracker):
        J = np.array([e.joints for e in _track(tracker, kp, hidden)])
        return np.linalg.norm((J - J[:, :1]) - (G - G[:, :1]), axis=-1)[:, INDEX][hidden[:, INDEX]].mean() * 1000

    free = err(LMTracker(demo.camera, demo.shape))
    full = err(LMTracker(demo.camera, demo.shape, models, pose_prior=POSE, regime="pooled", global_motion="fit"))
    diagonal = err(LMTracker(demo.camera, demo.shape, models, pose_prior=diag, regime="pooled", global_motion="fit"))
    assert full < 0.7 * free, (full, free)
    assert full < 0.75 * diagonal, (full, diagonal)


def test_fusion_predicts_a_hidden_finger_from_the_action(demo, models):
    """A synthetic execution of one action (exact keypoints of pose_k(mu_t, a)); the index finger is
    hidden for 20 frames while the action is decided: lm follows it with the model, lm-free keeps
    it where it was last seen, and lm's hidden keypoints are closer to the truth (measured 9 vs 18 mm)."""
    key = "power_cylinder"
    model = models[key]
    T = 50
    mu = np.linspace(0.0, 0.95, T)
    poses = np.repeat(demo.poses[200][None], T, axis=0)
    poses[:, 7:] = model.pose(mu, np.array([0.5, -0.3, 0.2, 0.0]))
    kp = np.ones((T, 21, 3))
    kp[..., :2] = project_keypoints(poses, demo.camera, demo.shape)
    hidden = np.zeros((T, 21), dtype=bool)
    hidden[25:45, INDEX] = True
    # The action is known: free's evidence offset forces the decision (the thesis's fusion).
    lm = _track(LMTracker(demo.camera, demo.shape, {key: model}, prior="thesis", free_log_evidence_offset=-1e3), kp,
                hidden)
    free = _track(LMTracker(demo.camera, demo.shape), kp, hidden)
    assert all(e.model == key for e in lm[5:45])
    G = forward_kinematics(poses, demo.shape)

    def err(est, frames: slice, joints=slice(None)):
        J = np.array([e.joints for e in est[frames]])
        return np.linalg.norm((J - J[:, :1]) - (G[frames] - G[frames, :1]), axis=-1)[:, joints].mean()

    occluded = slice(25, 45)
    assert err(lm, occluded, INDEX) < 0.7 * err(free, occluded, INDEX), (err(lm, occluded, INDEX),
                                                                         err(free, occluded, INDEX))
    # Where all keypoints are seen the fused estimate stays with the data (within 0.5 mm).
    assert err(lm, slice(5, 25)) < err(free, slice(5, 25)) + 5e-4


def test_minpack_called_directly_is_least_squares(demo, monkeypatch):
    """The free fit calls MINPACK's lmder as least_squares(method="lm") does (scipy's private name): same x,
    residuals, Jacobian and evaluation count as the public wrapper, bit for bit."""
    import handreplay.tracking.lm_tracker as lm

    real = lm._LMDER
    assert real is not None, "scipy.optimize._minpack._lmder is gone: the free fit falls back to least_squares"
    tracker = LMTracker(demo.camera, demo.shape)
    free, _ = _capture_problems(monkeypatch, tracker, demo, frames=(70, 71, 72))
    for residuals, jacobian, x0 in free:
        x_scale = np.full(26, 0.1)
        ours = LMTracker._solve(tracker, residuals, jacobian, x0, 8, x_scale)
        monkeypatch.setattr(lm, "_LMDER", None)
        ref = LMTracker._solve(tracker, residuals, jacobian, x0, 8, x_scale)
        monkeypatch.setattr(lm, "_LMDER", real)
        assert ours.x.tobytes() == ref.x.tobytes() and ours.fun.tobytes() == ref.fun.tobytes()
        assert ours.jac.tobytes() == ref.jac.tobytes() and ours.nfev == ref.nfev
