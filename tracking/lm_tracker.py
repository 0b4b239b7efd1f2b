"""Levenberg-Marquardt hand trackers: ``lm`` (free model and action priors) and ``lm-free``.

Every frame both fit the *free* model, the global pose and 20 finger angles, to the
visible 2D keypoints, starting from the previous solution (Panteleris et al., "Using a
single RGB frame for real time 3D hand pose estimation in the wild", WACV 2018):

    E_free(x) = 1/2 sum_j w_j |u_j(x) - z_j|^2 / s^2 + 1/2 |dx / sigma_step|^2,   w_j = c_j^3

``dx`` is the local increment (translation, rotation vector, angle steps) from the previous
solution, ``c_j`` the confidence (cubed: unreliable detections count little) and ``s`` the
pixel scale. ``lm-free`` is this fit alone. A finger whose clipped solution misses one of its
keypoints by more than ``restart_px`` is fitted once more from the middle of its joint range,
and the lower objective wins: without it a thumb whose unconstrained optimum had flipped
beyond its limits stayed pinned there, 100+ px off, for a hundred frames (demo 364-500).

``lm`` fits in addition, every frame, each action model k (``MotionModel``: pose(mu, a),
eq. 3.12) with the global pose, its phase mu, its latent a and the angles' deviation e
from the model as unknowns (angles = pose_k(mu, a) + e):

    E_k = data(g, pose_k(mu, a) + e) + 1/2 |dg / sigma_step|^2
          + 1/2 ((mu - mu_prev - rate) / sigma_phase)^2                    (temporal)
          + 1/2 |a|^2 + 1/2 (a - a_hat)^T Lambda (a - a_hat)               (latent prior)
          + 1/2 |(e - c) / sigma_deviation|^2                              (deviation prior)

the PPCA prior N(0, I) and the information (a_hat, Lambda) of the recent frames:
after each fit ``Lambda <- lambda (Lambda + H_aa)``, ``a_hat <- a`` (H_aa the data's
information on a), so the latent adapts online to the recent visible frames and older
frames are down-weighted by ``lambda`` a frame. The deviation's centre
``c = rho D / (1 + h sigma_deviation^2)`` is the joint's last deviation D, decaying by
``rho`` a frame, where the keypoints say little about the angle (h: the free fit's data
information on it) and 0 where they pin it: a hidden joint follows the model and keeps its
last observed deviation, a visible one is judged against the model itself.

The estimate fuses the action prior into the free fit instead of replacing it. The free
fit always continues from its own previous solution, so it is lm-free's bit for bit, and
while the decision is free it is the estimate. While it is action k the estimate is the
free fit times a Gaussian prior on the angles centred on the action's prediction
``pose_k(mu, a) + d`` (a product of Gaussians, ``_fuse``): d is each angle's deviation from
the model, followed by a per-angle Kalman filter (it decays by ``deviation_decay`` a frame
towards 0 and its variance grows towards ``prior_inflation`` sigma2_k). Where the keypoints
pin an angle the data wins; a hidden angle follows the model, whose latent and phase come
from the visible fingers (the action fit's data rows are the visible keypoints', so a
hidden finger contributes nothing), plus its last observed deviation. Measured on held-out
train subjects, replacing the estimate by the action's fit cost 30-100 % accuracy where the
keypoints are seen: the model's prediction misses the angles by ~0.1 rad, twice the free fit.

Switching: each model's log-evidence is the Laplace approximation of its marginal
likelihood, ``-E(x*) - 1/2 log det H + 1/2 log det P0`` (H = J^T J at the optimum, P0 the
prior precision), which charges the free model's 20 angles for their extra freedom
(Occam factor); ``free_log_evidence_offset`` calibrates free's against the actions' (chosen on
held-out train subjects so that < 5 % of free frames switch into an action); ``SwitchingCriterion`` turns
the evidences into a decision with hysteresis. The phase of an action only advances
(mu >= mu_prev). An action is entered at its beginning: a candidate (an action not decided)
starts afresh (mu = 0, no latent information) when its evidence falls
``candidate_reset_margin`` below free's or its phase completes; an execution that completes
(mu >= completion_phase, back to free) or aborts starts afresh too.

The action fits linearise the keypoint residuals at the free fit's optimum by default
(``action_data="linearised"``, see ``_fit_action``): evaluating the hand model costs
0.1-0.3 ms a call on one pose, which would allow only ~35 frames/s for six models.

Solvers. The action fits: the batched Levenberg-Marquardt of ``tracking.levenberg_marquardt``
(Marquardt damping, the budget of evaluations MINPACK had, ``max_nfev_action``), all models in one
call, in the free fit's 26-dimensional Gauss-Newton model (``_fit_actions``); on well-posed fits it
reaches scipy's optimum (``tests/test_lm_tracker.py``). The free fit:
``scipy.optimize.least_squares(method="lm")`` (MINPACK), kept because it serves the free fit as it
is: the core reaches a nearby low-residual optimum from a palm flipped by a bad start a frame
sooner, which then hides the lost track from ``recovery.TrackRecovery``'s residual test
(``tests/test_track_recovery.py``), so lm-free stays exactly what it was. The keypoint weights already
discount unreliable detections, so no robust loss is needed, and the only bounds (joint limits,
monotone phase) are enforced by clipping the solution.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from handreplay.tracking import kernels
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_FINGER_ANGLES,
    N_INCREMENT,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    clip_to_limits,
    forward_kinematics,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.keypoint_fit import initial_pose
from handreplay.tracking.levenberg_marquardt import Damping, laplace_log_evidence, levenberg_marquardt
from handreplay.tracking.motion_model import MotionModel, MotionTables
from handreplay.tracking.pose_prior import PosePrior
from handreplay.tracking.prior_fusion import PriorFusion
from handreplay.tracking.switching import SwitchingCriterion
from handreplay.tracking.tracker import (
    MODEL_FREE,
    Decision,
    Estimate,
    ModelFit,
    Observation,
    check_action_models,
)
from handreplay.tracking.tracker_settings import LMSettings, SettingsAttributes, configured, tracker_settings
from handreplay.tracking.views import initial_pose_views, pose_in_camera, rig_increment_jacobian, view_cameras

_N_GLOBAL = 6
_EMPTY3 = np.empty((0, 0, 0))
try:  # MINPACK's lmder, as scipy.optimize.least_squares(method="lm") calls it (a private name: checked in a test)
    from scipy.optimize._minpack import _lmder as _LMDER
except ImportError:  # pragma: no cover - another scipy layout: the public wrapper does the same
    _LMDER = None


@dataclass(frozen=True)
class _MinpackResult:
    """What the fits use of ``least_squares``' result."""

    x: np.ndarray
    fun: np.ndarray
    jac: np.ndarray
    nfev: int

_DAMPING = Damping(initial=1e-3, decrease=1.0 / 3.0, increase=8.0, maximum=1e10)
"""The fits' Levenberg-Marquardt damping (as the joint fit of tracking/ik.py)."""
_MID_ANGLES = 0.5 * (POSE_LOWER[7:] + POSE_UPPER[7:])


@dataclass
class _ActionState:
    """Per-action state carried between frames (reset when an execution ends)."""

    mu: float
    a_hat: np.ndarray
    info: np.ndarray
    deviation: np.ndarray = field(default_factory=lambda: np.zeros(N_FINGER_ANGLES))

    @classmethod
    def fresh(cls, q: int, deviation: np.ndarray | None = None) -> _ActionState:
        dev = np.zeros(N_FINGER_ANGLES) if deviation is None else deviation
        return cls(mu=0.0, a_hat=np.zeros(q), info=np.zeros((q, q)), deviation=dev)


@dataclass(frozen=True)
class _Fit:
    """One model's optimum: pose (27,) within the limits and as solved, the residuals and
    Jacobian (rows, vars) at the solution (data rows first), the keypoint rows' Jacobian
    w.r.t. the local increment at the solution (free fit only)."""

    pose: np.ndarray
    pose_unclipped: np.ndarray
    x: np.ndarray
    cost: float
    data_cost: float
    fun: np.ndarray
    jac: np.ndarray
    n_data: int
    nfev: int
    local_jac: np.ndarray | None


@dataclass(frozen=True)
class _ActionFit:
    """One action's optimum: pose (27,) within the limits, the objective and its data part, the
    Gauss-Newton Hessian of the objective at the solution (the model's own unknowns) for the
    evidence, and the keypoint rows' derivative w.r.t. the latent (rows, q) for its information."""

    pose: np.ndarray
    cost: float
    data_cost: float
    hessian: np.ndarray
    latent_jac: np.ndarray
    nfev: int


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(phi + h) = exp(J_l(phi) h) exp(phi) to first order."""
    theta2 = float(phi @ phi)
    x, y, z = float(phi[0]), float(phi[1]), float(phi[2])
    K = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    # I + a K + b K^2 as (a K + b K^2) + I: K's diagonal is 0, so each element sums the same terms in the same
    # order as written out; math's cos and sin are numpy's here (both libm) at a tenth of the call's cost.
    if theta2 < 1e-12:
        out = 0.5 * K
    else:
        theta = math.sqrt(theta2)
        out = ((1.0 - math.cos(theta)) / theta2) * K + ((theta - math.sin(theta)) / (theta2 * theta)) * (K @ K)
    out[0, 0] += 1.0
    out[1, 1] += 1.0
    out[2, 2] += 1.0
    return out


class LMTracker(SettingsAttributes):
    """Levenberg-Marquardt tracker; ``lm`` with action models, ``lm-free`` without (module docstring).

    Its settings are ``config`` (``LMSettings``: ``settings`` with the keyword ``overrides`` applied,
    e.g. ``LMTracker(camera, shape, sigma_px=3.0)``), read as attributes (``self.sigma_px``).
    """

    def __init__(
        self,
        camera: Camera,
        shape: HandShape,
        models: Mapping[str, MotionModel] | None = None,
        *,
        name: str | None = None,
        pose_prior: PosePrior | None = None,
        settings: LMSettings | None = None,
        **overrides: Any,
    ) -> None:
        self.config = configured(LMSettings, settings, overrides)
        self.camera = camera
        self.shape = shape
        self.models = dict(models or {})
        self.name = name if name is not None else ("lm" if self.models else "lm-free")
        self.model_names = (MODEL_FREE, *self.models)
        self.pose_prior = pose_prior
        self._validate()

    def _validate(self) -> None:
        """What the settings cannot check alone (``LMSettings`` checks each): the models and the pose prior."""
        if self.models and self.prior == "filter" and self.pose_prior is None:
            raise ValueError("prior='filter' needs the priors' pose prior (a priors file of format 2; "
                             "prior='thesis' runs without)")
        check_action_models(self.models)

    def settings(self) -> dict[str, object]:
        """Every setting that changes the output (JSON-serialisable): ``config``'s, where in effect."""
        return tracker_settings(self.name, list(self.models), self.config)

    # -- tracking ---------------------------------------------------------------------------

    def start(self, observation: Observation) -> Estimate:
        """Initialise from the first frame (``keypoint_fit.initial_pose``), then track it."""
        if observation.views:  # every view's first frame: the side and depth they agree on
            pose = initial_pose_views(observation, self.camera, self.shape)
        else:
            pose, _ = initial_pose(observation, self.camera, self.shape)
        self._pose = pose
        self._unobserved: tuple[np.ndarray, HandShape, Estimate, dict[str, Any]] | None = None
        self._criterion = SwitchingCriterion(self.model_names, self.switching)
        self._states = {k: _ActionState.fresh(m.n_components) for k, m in self.models.items()}
        self._motion_tables = MotionTables(list(self.models.values()))
        self._model_ids = {k: i for i, k in enumerate(self.models, start=1)}
        q, ia = self._motion_tables.q, _N_GLOBAL + 1
        # Per latent dimension q_k: the coordinates of the padded unknowns (size ia + q + 20) a model uses.
        self._used_coordinates = {int(qk): np.r_[np.arange(ia + qk), np.arange(ia + q, ia + q + N_FINGER_ANGLES)]
                                  for qk in self._motion_tables.q_of[1:]}
        self._fusion: tuple[str, np.ndarray, np.ndarray] | None = None
        self._prior = None
        if self.models and self.prior == "filter":
            assert self.pose_prior is not None
            precision = 1.0 / np.concatenate([self._global_sigmas(), np.full(N_FINGER_ANGLES, self.sigma_angle)]) ** 2
            self._prior = PriorFusion(self.pose_prior, self.models, motion=self.global_motion, regime=self.regime,
                                      iterations=self.filter_iterations, prior_precision=precision, step_aside=self.step_aside)
        return self._track(observation)

    def step(self, observation: Observation) -> Estimate:
        """Track the next frame from the previous solution."""
        if not hasattr(self, "_pose"):
            raise RuntimeError("call start() before step()")
        return self._track(observation)

    def relocate(self, pose: np.ndarray, shape: HandShape | None = None) -> None:
        """Continue the track from ``pose`` (27,), under ``shape`` when given, on the next step.

        The free fit's anchor moves to ``pose``; the actions' phases, latents and deviations stay.
        Used by ``tracking.supervisor`` to recover a lost track and to apply a new shape estimate.
        """
        if not hasattr(self, "_pose"):
            raise RuntimeError("call start() before relocate()")
        if shape is not None:
            self.shape = shape
        self._pose = clip_to_limits(np.asarray(pose, dtype=float))
        if self._prior is not None:
            self._prior.relocate(self._pose)

    def supervised(self, estimate: Estimate) -> Estimate:
        """``estimate`` as ``tracking.supervisor``'s outlier gate and lost-track recovery judge it (``supervise``).

        ``"fit"``: the free fit's pose, joints and keypoints in place of the estimate's. The track continues from
        the free fit, not from the estimate, so that is what a recovery has to find lost; judged by the estimate,
        a finger the fit left in a wrong basin stayed there while the prior made the estimate look plausible
        (leave-one-subject-out DexYCB under 5 % outliers: lm-free recovered 28 implausible fingers, lm 3). The
        gate then judges the keypoints against the fit as lm-free's judges them against its own, so lm's free
        fit stays lm-free's with the gate too. ``"estimate"`` (and every tracker without priors): ``estimate``.
        """
        fit = (estimate.fits or {}).get(MODEL_FREE) if self.models and self.supervise == "fit" else None
        if fit is None:
            return estimate
        joints = forward_kinematics(fit.pose, self.shape)
        return replace(estimate, pose=fit.pose.copy(), joints=joints, keypoints=self.camera.project(joints))

    def _track(self, obs: Observation) -> Estimate:
        if not self.models and not obs.any_visible:
            return self._track_unobserved(obs)
        self._unobserved = None
        return self._track_observed(obs)

    def _track_unobserved(self, obs: Observation) -> Estimate:
        """A frame with no keypoint observed, without models: the free fit has only its prior, whose
        optimum is the previous pose, so the estimate is the prediction. The first such frame is
        solved as any other; while the pose and shape stay as it left them the next ones cost a
        decision update and copies (a recording of 10^5 mostly empty frames took minutes)."""
        kept = self._unobserved
        if kept is None or kept[1] is not self.shape or not np.array_equal(kept[0], self._pose):
            anchor = self._pose.copy()
            estimate = self._track_observed(obs)
            self._unobserved = (anchor, self.shape, estimate, dict(self._evidence))
            # the same inputs again (the fit left the pose where it was) give the same estimate
            if not np.array_equal(anchor, self._pose):
                self._unobserved = None
            return estimate
        _, _, estimate, evidence = kept
        decision = self._criterion.update(evidence, phase=None)
        return replace(estimate, pose=estimate.pose.copy(), joints=estimate.joints.copy(),
                       keypoints=estimate.keypoints.copy(), latent=estimate.latent.copy(), decision=decision)

    def _track_observed(self, obs: Observation) -> Estimate:
        free = self._fit_free(obs)
        h = np.einsum("ri,ri->i", free.jac[: free.n_data, _N_GLOBAL:], free.jac[: free.n_data, _N_GLOBAL:])
        fits = {MODEL_FREE: ModelFit(pose=free.pose, cost=free.cost, data_cost=free.data_cost, iterations=free.nfev)}
        evidence = {MODEL_FREE: float(laplace_log_evidence(free.cost, free.jac.T @ free.jac, self._free_prior_logdet()))
                    + self.free_log_evidence_offset}
        self._evidence = evidence
        current = self._criterion.model
        if self.models:
            for key, (fit, mu, a, e, logdet0) in zip(self.models, self._fit_actions(obs, free, h)):
                evidence[key] = float(laplace_log_evidence(fit.cost, fit.hessian, logdet0))
                fits[key] = self._update_action(key, fit, mu, a, e)
        phase = fits[current].phase if current != MODEL_FREE else None
        decision = self._criterion.update(evidence, phase=phase)
        self._after_decision(decision, current, evidence)
        chosen = fits[decision.model]
        # The free fit runs on as lm-free would (from its own previous solution). The estimate is
        # the free fit filtered under the learnt prior (prior="filter"), or, as the thesis has it
        # (prior="thesis"), the free fit fused with the decided action's prior while one is decided.
        self._pose = free.pose
        step = None
        if self._prior is not None:
            step = self._filtered(obs, free, decision, fits)
            pose = step.pose
        else:
            pose = free.pose if decision.model == MODEL_FREE else self._fuse(free, decision.model, chosen)
            if decision.model == MODEL_FREE:
                self._fusion = None
        joints = forward_kinematics(pose, self.shape)
        return Estimate(
            pose=pose.copy(),
            joints=joints,
            keypoints=self.camera.project(joints),
            model=decision.model,
            phase=chosen.phase,
            latent=chosen.latent.copy(),
            decision=decision,
            fits=fits,
            prior_step=step,
        )

    def _filtered(self, obs: Observation, free: _Fit, decision: Decision, fits: Mapping[str, ModelFit]):
        """One step of the learnt prior's filter on the free fit (``tracking.prior_fusion``)."""
        assert self._prior is not None and free.local_jac is not None
        J, r = free.local_jac, free.fun[: free.n_data]

        def linearize(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            # only on the frames whose posterior lies far from the free fit (an iterated update)
            vis, z, scale = self._weights(obs)
            if obs.views:
                return _linearized_views(self._cache(obs, vis), pose, z, scale)
            uv, Jl = projected_jacobian_local(pose[None], self.camera, self.shape)
            Jk = scale[:, None] * Jl[0][vis].reshape(-1, N_INCREMENT)
            rk = scale * (uv[0][vis] - z).ravel()
            return Jk.T @ Jk, Jk.T @ rk

        phases = {k: fits[k].phase for k in self.models}
        return self._prior.step(free.pose_unclipped, J.T @ J, J.T @ r, float(r @ r), free.n_data,
                                decided=decision.model, posterior=decision.posterior, phases=phases,
                                linearize=linearize)

    def _after_decision(self, decision: Decision, previous: str, evidence: Mapping[str, float]) -> None:
        """Executions that ended (completed or aborted) start afresh; so do candidate actions (not
        decided) that complete or whose evidence falls ``candidate_reset_margin`` below free's:
        an action can only be entered at its beginning."""
        for key, state in self._states.items():
            if key == decision.model:
                continue
            poor = evidence[key] < evidence[MODEL_FREE] - self.candidate_reset_margin
            if previous == key or poor or state.mu >= self.switching.completion_phase:
                self._states[key] = _ActionState.fresh(self.models[key].n_components, state.deviation)

    # -- residuals ---------------------------------------------------------------------------

    def _weights(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Visible keypoint indices, their observed pixels and row scales sqrt(c^p) / s (per coordinate).

        Several cameras: every view's, stacked camera by camera (``_ViewsCache`` stacks the rows alike)."""
        if obs.views:
            parts = [self._view_weights(view) for view in obs.all_views]
            return tuple(np.concatenate(part) for part in zip(*parts))  # type: ignore[return-value]
        return self._view_weights(obs)

    def _view_weights(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_weights`` of one camera's observation."""
        vis = np.flatnonzero(obs.visible)
        scale = np.sqrt(obs.confidence[vis] ** self.confidence_power) / self.sigma_px
        return vis, obs.keypoints[vis], np.repeat(scale, 2)

    def _cache(self, obs: Observation, vis: np.ndarray) -> _KeypointCache:
        """The visible keypoints' projections and Jacobians: camera 0's, or every view's stacked (``_weights``)."""
        if not obs.views:
            return _KeypointCache(self.camera, self.shape, vis)
        return _ViewsCache(self.camera, self.shape, obs)

    def _global_sigmas(self) -> np.ndarray:
        return np.array([self.sigma_translation] * 3 + [self.sigma_rotation] * 3)

    def _free_prior_logdet(self) -> float:
        sig = np.concatenate([self._global_sigmas(), np.full(N_FINGER_ANGLES, self.sigma_angle)])
        return float(-2.0 * np.sum(np.log(sig)))

    def _solve(self, residuals, jacobian, x0: np.ndarray, max_nfev: int, x_scale: np.ndarray):
        """MINPACK's lmder as ``least_squares(method="lm")`` runs it (same iterates), called directly where
        scipy has it: the wrapper around it cost a third of the free fit."""
        tol = self.tolerance
        if _LMDER is None:
            return least_squares(residuals, x0, jac=jacobian, method="lm", max_nfev=max_nfev, x_scale=x_scale,
                                 ftol=tol, xtol=tol, gtol=tol)
        x, info, _ = _LMDER(residuals, jacobian, np.array(x0, dtype=float), (), True, False, tol, tol, tol,
                            int(max_nfev), 100.0, 1.0 / np.asarray(x_scale, dtype=float))
        return _MinpackResult(x=x, fun=info["fvec"], jac=np.atleast_2d(jacobian(x)), nfev=int(info["nfev"]))

    def _fit_free(self, obs: Observation) -> _Fit:
        anchor = self._pose
        vis, z, scale = self._weights(obs)
        inv_sigma = 1.0 / np.concatenate([self._global_sigmas(), np.full(N_FINGER_ANGLES, self.sigma_angle)])
        cache = self._cache(obs, vis)

        def pose_of(x: np.ndarray) -> np.ndarray:
            return apply_increment(anchor, x)

        def residuals(x: np.ndarray) -> np.ndarray:
            uv = cache.pixels(pose_of(x))
            return np.concatenate([scale * (uv - z).ravel(), inv_sigma * x])

        n_rows, prior_rows = scale.size, np.diag(inv_sigma)

        def jacobian(x: np.ndarray) -> np.ndarray:
            Jk = cache.jacobian(pose_of(x))
            Jk[:, 3:6] = Jk[:, 3:6] @ _left_jacobian(x[3:6])
            out = np.empty((n_rows + N_INCREMENT, N_INCREMENT))  # [scaled keypoint rows; the step prior's rows]
            np.multiply(scale[:, None], Jk, out=out[:n_rows])
            out[n_rows:] = prior_rows
            return out

        def clipped(x: np.ndarray) -> np.ndarray:
            xc = x.copy()
            xc[_N_GLOBAL:] = np.clip(anchor[7:] + x[_N_GLOBAL:], POSE_LOWER[7:], POSE_UPPER[7:]) - anchor[7:]
            return residuals(xc)

        if not vis.size:
            # Nothing observed: the objective is the step prior alone, whose minimum is no step, where MINPACK
            # stops after its first evaluation; the same result without the solver (issue 23: empty frames).
            x = np.zeros(N_INCREMENT)
            solved = pose_of(x)
            res = _MinpackResult(x=x, fun=inv_sigma * x, jac=np.diag(inv_sigma), nfev=1)  # residuals(x), jacobian(x)
            return self._finish(clip_to_limits(solved), solved, x, None, res, 0,
                                np.zeros((0, N_INCREMENT)) if self.models else None)
        res = self._solve(residuals, jacobian, np.zeros(N_INCREMENT), self.max_nfev_free, 1.0 / inv_sigma)
        r_clip = clipped(res.x)
        bad = self._misfit_fingers(r_clip[: 2 * len(vis)], scale, vis)
        if bad.size:
            # A finger in a wrong basin (a flexion flip, often one whose optimum lies beyond the joint
            # limits, so that the clipped pose misses the keypoints) cannot come back by local steps
            # from the previous solution: start it again from the middle of its range and keep the
            # start whose clipped optimum has the lower objective.
            x0 = np.zeros(N_INCREMENT)
            idx = (4 * bad[:, None] + np.arange(4)).ravel()
            x0[_N_GLOBAL + idx] = _MID_ANGLES[idx] - anchor[7 + idx]
            retry = self._solve(residuals, jacobian, x0, self.max_nfev_free, 1.0 / inv_sigma)
            r_retry = clipped(retry.x)
            if r_retry @ r_retry < r_clip @ r_clip:
                res = retry
        solved = pose_of(res.x)
        local = scale[:, None] * cache.jacobian(solved) if self.models else None
        return self._finish(clip_to_limits(solved), solved, res.x, None, res, 2 * len(vis), local)

    def _misfit_fingers(self, r: np.ndarray, scale: np.ndarray, vis: np.ndarray) -> np.ndarray:
        """Fingers (0-4) with a visible keypoint more than ``restart_px`` from its observation."""
        err = np.hypot(*(r / np.maximum(scale, 1e-12)).reshape(-1, 2).T)
        far = vis[(err > self.restart_px) & (scale[::2] > 0)]
        return np.unique((far[far > 0] - 1) // 4)

    def _finish(self, pose, solved, x, residuals, res, n_data: int, local_jac) -> _Fit:
        """The fit at ``x``; ``residuals`` re-evaluates them where x differs from the solver's."""
        r = res.fun if residuals is None else residuals(x)
        cost = 0.5 * float(r @ r)
        data_cost = 0.5 * float(r[:n_data] @ r[:n_data])
        return _Fit(pose=pose, pose_unclipped=solved, x=x, cost=cost, data_cost=data_cost, fun=r, jac=res.jac,
                    n_data=n_data, nfev=int(res.nfev), local_jac=local_jac)

    def _fit_actions(self, obs: Observation, free: _Fit, h: np.ndarray) -> list[tuple]:
        """Fit every action model k at once: x = (global increment, mu, a, e), angles ``pose_k(mu, a) + e``.

        Returns, per model in order, (fit, mu, a, e, log det P0). The deviation e ~ N(c, sigma_deviation^2)
        has its centre c = rho D / (1 + h sigma_deviation^2) at the decayed last deviation D
        where the keypoints say little about an angle (free fit's data information h) and 0
        where they pin it, so that a hidden joint keeps its last deviation from the model
        while a visible one is judged against the model itself (which the evidence needs).

        The data term of every model is |r(pose)|^2 / 2 with the keypoint residuals r of the free
        fit. ``action_data="linearised"`` replaces r by its first-order expansion at the free fit's
        optimum x*, r ~ r* + J* Delta (the Gauss-Newton model of the same data term, second-order
        accurate in the pose difference Delta), so the data term and its derivatives are
        c* + 2 b*^T Delta + Delta^T G* Delta with G* = J*^T J*, b* = J*^T r*: no kinematics and no
        residual vectors per evaluation, only 26 x 26 algebra; ``"keypoints"`` evaluates them
        exactly at each pose. Delta (26) is T x with T = [global block | d pose_k / d(mu, a) | I]
        (the motion model's derivative, ``MotionTables.pose_jacobian``). All models are one batch
        of the ``levenberg_marquardt`` core (models with fewer latent dimensions padded and their
        padding held fixed); the phase is clipped to [mu_prev, 1] after the solve.
        """
        keys = list(self.models)
        K = len(keys)
        tables = self._motion_tables
        ids = np.arange(1, K + 1)
        qs = tables.q_of[1:]
        q = tables.q
        ia, ie = _N_GLOBAL + 1, _N_GLOBAL + 1 + q
        n = ie + N_FINGER_ANGLES
        inv_g = 1.0 / self._global_sigmas()
        inv_e = 1.0 / self.sigma_deviation
        exact = self.action_data == "keypoints"
        if exact:
            anchor, dg0 = self._pose, np.zeros(_N_GLOBAL)
            vis, z, scale = self._weights(obs)
            cache = self._cache(obs, vis)
        else:
            assert free.local_jac is not None  # the linearised mode keeps the free fit's Jacobian
            anchor, dg0 = free.pose_unclipped, free.x[:_N_GLOBAL]
            J0, r0 = free.local_jac, free.fun[: free.n_data]
            G0, b0, c0 = np.ascontiguousarray(J0.T @ J0), J0.T @ r0, float(r0 @ r0)
        theta0 = anchor[7:]
        states = [self._states[k] for k in keys]
        mu_centre = np.array([st.mu + self.phase_rate for st in states])
        lo = np.array([st.mu for st in states])
        a_hat = np.zeros((K, q))
        info = np.zeros((K, q, q))  # the latent's information from the recent frames, L L^T (_cholesky_psd)
        for j, st in enumerate(states):
            a_hat[j, : qs[j]] = st.a_hat
            L = _cholesky_psd(st.info)
            info[j, : qs[j], : qs[j]] = L @ L.T
        centre = self.deviation_decay * np.array([st.deviation for st in states]) / (1.0 + h * self.sigma_deviation**2)
        # The priors, quadratic in x: global step inv_g (dg0 + dg), phase (mu - mu_centre) / sigma_phase, latent
        # N(0, I) and its information (a - a_hat)^T info (a - a_hat), deviation (e - c) / sigma_deviation; their
        # Hessian C is constant.
        w_g, w_mu, w_e = inv_g**2, 1.0 / self.sigma_phase**2, inv_e**2
        C = np.zeros((K, n, n))
        C[:, np.arange(_N_GLOBAL), np.arange(_N_GLOBAL)] = w_g
        C[:, _N_GLOBAL, _N_GLOBAL] = w_mu
        C[:, ia:ie, ia:ie] = np.eye(q) + info
        C[:, np.arange(ie, n), np.arange(ie, n)] = w_e
        fixed = np.arange(n)[None, :] >= (ia + qs)[:, None]
        fixed[:, ie:] = False

        def prior_terms(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The priors' cost 1/2 sum of squares (m,) and gradient (m, n)."""
            dg = dg0 + x[:, :_N_GLOBAL]
            dmu = x[:, _N_GLOBAL] - mu_centre[rows]
            a = x[:, ia:ie]
            ia_info = np.einsum("mpq,mq->mp", info[rows], a - a_hat[rows])
            de = x[:, ie:] - centre[rows]
            cost = 0.5 * (dg * dg @ w_g + w_mu * dmu * dmu + np.einsum("mq,mq->m", a, a)
                          + np.einsum("mq,mq->m", a - a_hat[rows], ia_info) + w_e * np.einsum("md,md->m", de, de))
            grad = np.concatenate([w_g * dg, (w_mu * dmu)[:, None], a + ia_info, w_e * de], axis=1)
            return cost, grad

        def poses_of(x: np.ndarray, rows: np.ndarray, theta: np.ndarray) -> np.ndarray:
            pose = apply_increment(anchor, np.concatenate([x[:, :_N_GLOBAL], np.zeros((len(x), N_FINGER_ANGLES))], axis=1))
            pose[:, 7:] = theta + x[:, ie:]
            return pose

        def data(x: np.ndarray, rows: np.ndarray, theta: np.ndarray, want: bool):
            """|r|^2 (m,) and, with ``want``, J^T r (m, 26) and J^T J (m, 26, 26) w.r.t. the local increment."""
            if exact:
                out = []
                for pose in poses_of(x, rows, theta):
                    r = scale * (cache.pixels(pose) - z).ravel()
                    Jk = scale[:, None] * cache.jacobian(pose) if want else None
                    out.append((float(r @ r), None if Jk is None else Jk.T @ r, None if Jk is None else Jk.T @ Jk))
                rr = np.array([o[0] for o in out])
                if not want:
                    return rr, None, None
                return rr, np.array([o[1] for o in out]), np.array([o[2] for o in out])
            D = np.concatenate([x[:, :_N_GLOBAL], theta + x[:, ie:] - theta0], axis=1)
            GD = D @ G0
            rr = c0 + 2.0 * D @ b0 + np.einsum("mi,mi->m", GD, D)
            return rr, (b0 + GD if want else None), (np.broadcast_to(G0, (len(x),) + G0.shape) if want else None)

        def compiled_terms(x: np.ndarray, rows: np.ndarray, want: bool):
            """The linearised fits' objective (and gradient, Hessian, T) in one compiled call."""
            m = len(x)
            c, g = np.empty(m), np.zeros((m, n))
            H, T = (np.empty((m, n, n)), np.empty((m, N_INCREMENT, n))) if want else (_EMPTY3, _EMPTY3)
            kernels.action_fit.action_fit_terms(np.ascontiguousarray(x), ids[rows], tables.rows, tables.n_frames, tables.F, G0,
                                                b0, c0, theta0, dg0, w_g, w_mu, mu_centre[rows], info[rows], a_hat[rows], w_e,
                                                centre[rows], want, c, g, H, T)
            return c, g, H, T

        def cost(x: np.ndarray, rows: np.ndarray) -> np.ndarray:
            if not exact:
                return compiled_terms(x, rows, False)[0]
            theta = tables.pose(ids[rows], x[:, _N_GLOBAL], x[:, ia:ie])
            rr, _, _ = data(x, rows, theta, False)
            return 0.5 * rr + prior_terms(x, rows)[0]

        def model(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            if not exact:
                return compiled_terms(x, rows, True)[1:]
            theta, dtheta = tables.pose_jacobian(ids[rows], x[:, _N_GLOBAL], x[:, ia:ie])
            _, g_inc, H_inc = data(x, rows, theta, True)
            T = np.zeros((len(x), N_INCREMENT, n))
            T[:, :_N_GLOBAL, :_N_GLOBAL] = np.eye(_N_GLOBAL)
            if exact:  # the global increment is composed on the anchor: the left Jacobian of SO(3)
                T[:, 3:6, 3:6] = [_left_jacobian(xi[3:6]) for xi in x]
            T[:, _N_GLOBAL:, _N_GLOBAL:ie] = dtheta
            T[:, _N_GLOBAL:, ie:] = np.eye(N_FINGER_ANGLES)
            g = np.einsum("mij,mi->mj", T, g_inc) + prior_terms(x, rows)[1]
            H = np.matmul(np.matmul(T.transpose(0, 2, 1), H_inc), T) + C[rows]
            return g, H, T

        x0 = np.zeros((K, n))
        x0[:, _N_GLOBAL] = np.clip(mu_centre, lo, 1.0)
        x0[:, ia:ie] = a_hat
        x0[:, ie:] = centre

        def solve_model(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            g, H, _ = model(x, rows)
            return g, H

        if free.n_data:
            sol = levenberg_marquardt(x0, cost, solve_model, lambda x, d, rows: x + d, damping=_DAMPING,
                                      max_iterations=max(int(self.max_nfev_action) - 1, 0), ftol=self.tolerance,
                                      fixed=fixed)
            x_sol, iterations = sol.x, sol.iterations
        else:
            # Nothing observed: no data term, so the objective is the priors alone, a quadratic whose minimum
            # is known (no global step, phase and deviation at their centres, the latent's posterior mean).
            # Iterating towards it made an empty frame of lm cost ~1 ms (issue 23: 10^5 such frames).
            x_sol, iterations = x0.copy(), np.zeros(K, dtype=np.int64)
            x_sol[:, :_N_GLOBAL] = -dg0
            x_sol[:, _N_GLOBAL] = mu_centre
            x_sol[:, ia:ie] = np.linalg.solve(np.eye(q) + info, np.einsum("mpq,mq->mp", info, a_hat)[..., None])[..., 0]
        every = np.arange(K)
        _, H_sol, T_sol = model(x_sol, every)  # at the solution, before the phase is clipped
        x = x_sol.copy()
        x[:, _N_GLOBAL] = np.clip(x[:, _N_GLOBAL], lo, 1.0)
        theta = tables.pose(ids, x[:, _N_GLOBAL], x[:, ia:ie])
        rr, _, _ = data(x, every, theta, False)
        prior_cost, _ = prior_terms(x, every)
        poses = clip_to_limits(poses_of(x, every, theta))
        if exact:
            theta_solved = tables.pose(ids, x_sol[:, _N_GLOBAL], x_sol[:, ia:ie])
            J_latent = scale[:, None] * np.array([cache.jacobian(p) for p in poses_of(x_sol, every, theta_solved)])
        else:
            assert free.local_jac is not None
            J_latent = np.broadcast_to(free.local_jac, (K,) + free.local_jac.shape)
        latent_jacs = np.matmul(J_latent[:, :, _N_GLOBAL:], T_sol[:, _N_GLOBAL:, ia:ie])
        # log det P0 of each model's priors (the latent's: det(I + info) over its own dimensions).
        # Padded by slices, not np.pad: five np.pad calls were a tenth of an empty frame's cost (issue 26).
        padded = np.zeros((K, q, q))
        for j, st in enumerate(states):
            padded[j, : qs[j], : qs[j]] = st.info
        logdet_info = np.linalg.slogdet(np.eye(q) + padded)[1]
        logdet_fixed = float(-2.0 * np.sum(np.log(self._global_sigmas())) - 2.0 * np.log(self.sigma_phase)
                             - 2.0 * N_FINGER_ANGLES * np.log(self.sigma_deviation))
        out = []
        for j in range(K):
            qj = int(qs[j])
            used = self._used_coordinates[qj]
            fit = _ActionFit(pose=poses[j], cost=float(0.5 * rr[j] + prior_cost[j]), data_cost=0.5 * float(rr[j]),
                             hessian=H_sol[j][used][:, used], latent_jac=latent_jacs[j, :, :qj],
                             nfev=int(iterations[j]) + 1)
            out.append((fit, float(x[j, _N_GLOBAL]), x[j, ia : ia + qj].copy(), x[j, ie:].copy(),
                        logdet_fixed + float(logdet_info[j])))
        return out

    def _fuse(self, free: _Fit, key: str, fit: ModelFit) -> np.ndarray:
        """The free fit times the action's prior on the angles (a Kalman filter on the deviation
        d = theta - pose_k(mu, a) from the model, per angle):

            d- = rho d,   V- = rho^2 V + (1 - rho^2) s^2,   s^2 = prior_inflation sigma2_k
            V = diag(H^-1),   d = theta - pose_k(mu, a)

        that is theta = theta* + H^-1 (pose_k + d- - theta*) / V-, with H = J*^T J* + I / sigma_angle^2
        + diag(1 / V-): the free fit's Gauss-Newton quadratic at its optimum theta* (J* its keypoint
        rows' Jacobian w.r.t. the angles) times the prior. The global pose stays the free fit's
        (letting it move traded angle gains for wrist rotation errors: +40 % wrist-aligned error on
        the train subjects).
        Where keypoints pin an angle the data wins; a hidden one follows the model (latent and
        phase from the visible fingers) plus its last observed deviation, which decays by rho a
        frame (s^2: PPCA's sigma2 under-estimates the held-out residual, hence the inflation).
        An execution starts with d = 0, V = s^2.
        """
        q = self._motion_tables.q
        a = np.zeros((1, q))
        a[0, : len(fit.latent)] = fit.latent
        model_angles = self._motion_tables.pose(np.array([self._model_ids[key]]), np.array([fit.phase]), a)[0]
        s2 = self.prior_inflation * self.models[key].sigma2
        rho = self.deviation_decay
        if self._fusion is None or self._fusion[0] != key:
            d, V = np.zeros(N_FINGER_ANGLES), np.full(N_FINGER_ANGLES, s2)
        else:
            _, d_prev, V_prev = self._fusion
            d, V = rho * d_prev, rho**2 * V_prev + (1.0 - rho**2) * s2
        assert free.local_jac is not None
        J = free.local_jac[:, _N_GLOBAL:]
        theta0 = free.pose_unclipped[7:]
        H = J.T @ J
        H[np.diag_indices_from(H)] += self.sigma_angle**-2.0 + 1.0 / V
        theta = theta0 + np.linalg.solve(H, (model_angles + d - theta0) / V)
        pose = free.pose_unclipped.copy()
        pose[7:] = theta
        pose = clip_to_limits(pose)
        self._fusion = (key, pose[7:] - model_angles, np.diag(np.linalg.inv(H)))
        return pose

    def _update_action(self, key: str, fit: _ActionFit, mu: float, a: np.ndarray, e: np.ndarray) -> ModelFit:
        """Carry the phase, the latent information (with forgetting) and the deviations to the next frame."""
        state = self._states[key]
        state.info = self.latent_forgetting * (state.info + fit.latent_jac.T @ fit.latent_jac)
        state.a_hat = a
        state.mu = mu
        state.deviation = e
        return ModelFit(pose=fit.pose, cost=fit.cost, data_cost=fit.data_cost, phase=mu, latent=a.copy(),
                        iterations=fit.nfev)


def _cholesky_psd(A: np.ndarray) -> np.ndarray:
    """L with L L^T = A for a symmetric positive semi-definite A (zero matrix allowed)."""
    if not np.any(A):
        return np.zeros_like(A)
    return np.linalg.cholesky(A + 1e-12 * np.eye(A.shape[0]))


class _KeypointCache:
    """Projections and local Jacobians of the visible keypoints, remembered for the last poses.

    ``least_squares`` evaluates the residuals and Jacobian at x0 itself and MINPACK again, and
    the Jacobian once more at the solution; remembering the last few poses skips the repeats.
    """

    def __init__(self, camera: Camera, shape: HandShape, visible: np.ndarray) -> None:
        self.camera = camera
        self.shape = shape
        self.visible = visible
        self._uv: list[tuple[bytes, np.ndarray]] = []
        self._jac: list[tuple[bytes, np.ndarray, np.ndarray]] = []

    def pixels(self, pose: np.ndarray) -> np.ndarray:
        """(n_visible, 2) projected visible keypoints of ``pose`` (27,)."""
        key = pose.tobytes()
        for k, uv in self._uv + [(j[0], j[1]) for j in self._jac]:
            if k == key:
                return uv
        uv = self._pixels(pose)
        self._uv = [*self._uv[-1:], (key, uv)]
        return uv

    def jacobian(self, pose: np.ndarray) -> np.ndarray:
        """(2 n_visible, 26) d pixels / d local increment of the visible keypoints (a fresh array)."""
        key = pose.tobytes()
        for k, _, J in self._jac:
            if k == key:
                return J.copy()
        uv, J = self._jacobian(pose)
        self._jac = [*self._jac[-1:], (key, uv, J)]
        return J.copy()

    def _pixels(self, pose: np.ndarray) -> np.ndarray:
        return project_keypoints(pose, self.camera, self.shape)[self.visible]

    def _jacobian(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv, J = projected_jacobian_local(pose[None], self.camera, self.shape)
        return uv[0][self.visible], J[0][self.visible].reshape(-1, N_INCREMENT)


class _ViewsCache(_KeypointCache):
    """``_KeypointCache`` over every camera of a rig: the visible keypoints of camera 0, then of camera 1, ...,
    each view projected through its camera from the rig-frame pose (``tracking.views``). Views with camera 0's
    intrinsics (the rigs of the field mostly have one model of camera) share one kernel call: the poses as
    each camera sees them, batched."""

    def __init__(self, camera: Camera, shape: HandShape, obs: Observation) -> None:
        super().__init__(camera, shape, obs.visible)
        self.views = [(c, c.camera, view.visible) for c, view in zip(view_cameras(camera, obs), obs.all_views)]
        self.batched = all(cam == camera for _, cam, _ in self.views)

    def _seen(self, pose: np.ndarray) -> np.ndarray:
        return np.stack([pose_in_camera(pose, rc) for rc, _, _ in self.views])

    def _pixels(self, pose: np.ndarray) -> np.ndarray:
        if self.batched:
            uv = project_keypoints(self._seen(pose), self.camera, self.shape)
            return np.concatenate([uv[c][vis] for c, (_, _, vis) in enumerate(self.views)])
        return np.concatenate([project_keypoints(pose_in_camera(pose, rc), cam, self.shape)[vis]
                               for rc, cam, vis in self.views])

    def _jacobian(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.batched:
            uv_all, J_all = projected_jacobian_local(self._seen(pose), self.camera, self.shape)
            parts = [(uv_all[c], J_all[c]) for c in range(len(self.views))]
        else:
            parts = []
            for rc, cam, _ in self.views:
                uv, J = projected_jacobian_local(pose_in_camera(pose, rc)[None], cam, self.shape)
                parts.append((uv[0], J[0]))
        uvs = [uv[vis] for (uv, _), (_, _, vis) in zip(parts, self.views)]
        Js = [rig_increment_jacobian(J[vis].reshape(-1, N_INCREMENT), rc) for (_, J), (rc, _, vis) in zip(parts, self.views)]
        return np.concatenate(uvs), np.concatenate(Js)


def _linearized_views(cache: _KeypointCache, pose: np.ndarray, z: np.ndarray, scale: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """J^T J and J^T r of every view's weighted keypoint residuals at ``pose`` (the prior filter's relinearisation)."""
    Jk = scale[:, None] * cache.jacobian(pose)
    rk = scale * (cache.pixels(pose) - z).ravel()
    return Jk.T @ Jk, Jk.T @ rk


__all__ = ["LMTracker"]
