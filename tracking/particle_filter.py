"""Particle filter over (model, global pose, free angles or phase + latent): ``pf`` and ``pf-free``.

A particle is free (model 0: global pose and 20 free finger angles) or performs action k
(global pose, phase mu in [0, 1], its own phase rate r and latent a; its angles are
``pose_k(mu, a)``, eq. 3.12). One step (thesis 5.3, with an optimisation-informed proposal):

1. Transitions. An action particle that reached mu = 1 last frame becomes free with its
   angles ``pose_k(1, a)``; a free particle enters action k with probability ``p_enter``
   a frame. Its phase is drawn uniformly within ``entry_spread`` about the phase in
   [0, ``entry_phase``] where last frame's free optimum posture is likeliest under the
   action's PPCA (eq. 3.5): the start postures of the actions look alike, so the hand is
   often some way into an action before the data can tell; an entrant at phase 0 would lag.
   Its latent is the one that best explains its own angles at that phase (PPCA posterior
   mean, eq. 3.6). Both are data-driven proposals without an importance correction.
2. Dynamics. Global pose: random walk (translation ``sigma_translation``, rotation vector
   ``sigma_rotation``). Free angles: random walk ``sigma_angle`` within the joint limits.
   Action: mu_t = mu_{t-1} + r_t, with r drawn log-normal when the particle enters (median
   ``phase_rate``, log-spread ``phase_rate_spread``) and walking slowly after
   (r_t = r_{t-1} exp(``rate_jitter`` eps)); an execution keeps its pace, so the cloud holds
   fast and slow executions and the weights choose. The phase only advances. The latent
   takes a_t = sqrt(1 - s_a^2) a_{t-1} + s_a eps, an AR(1) walk whose stationary law is
   the PPCA prior N(0, I). All normal numbers of a step come from one generator call.
3. Mean shift (Shan et al. 2007, "Real-time hand tracking using a mean shift embedded
   particle filter"). Each model's predicted weighted-mean particle takes
   ``shift_iterations`` damped Gauss-Newton steps on the robust keypoint cost plus the
   dynamics prior (free: 26-DoF local increment; action: global pose, mu and a through
   ``MotionModel.pose_jacobian``), all models in one batched solve, and the model's
   particles move by the result. The objective holds the step to the prediction with
   ``shift_regularisation`` times the dynamics precision P. With ``shift_cost`` each of the
   model's weights takes the expected importance correction log p/q = -delta^T P delta / 2
   (off: it starves the action clouds, 0.03 of the action frames recognised on
   recordings/train).
4. Weights: w_i ~ w_{i,t-1} p(z_t | x_i) with the shared robust, confidence-weighted
   ``keypoint_fit.log_likelihood``.
5. Evidence for the switching criterion (``evidence``). ``"laplace"`` (default): the
   Laplace approximation of log p(z_t | model, z_1:t-1) at the model's mean-shift optimum,
   -E(x*) - delta^T P delta / 2 - log det(I + P^-1 H) / 2 (see ``_laplace_evidence``).
   ``"particles"``: the log of the predicted-weight mean likelihood of the model's
   particles. The particle average favours whichever model has the tighter cloud once the
   mean shift has moved every cloud onto the data, and so called free motion an action
   (13 % of free frames on recordings/train); the Laplace form charges free motion its
   20 free angles (the Occam factor). -inf for a model without particles.
6. Estimate (``estimate``). ``"optimum"`` (default): the mean-shift optimum of the model
   the switching criterion decides, i.e. one Gauss-Newton refinement of that model's
   predicted weighted mean on this frame's keypoints; not an average of the cloud, which
   is degenerate (median ESS ~10) and averages poses of different quality. ``"mean"``:
   the weighted mean of that model's particles (quaternions sign-aligned, averaged and
   normalised); used as well where this frame had no mean shift (no keypoint visible).
7. Resampling when ESS < ``ess_threshold`` N: systematic, per model, every model that has
   particles keeping at least ``model_floor`` N of them (weight W_m / n_m each, so the
   weighted cloud is unchanged in expectation); this keeps free motion and every
   entered action represented, so the criterion can always switch back.

``pf-free`` is the same filter with no models: free particles only. Unless given other
switching settings, the filter uses ``tracker_settings.PF_SWITCHING``; its settings are
``tracker_settings.PFSettings``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from handreplay.tracking import kernels
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_FINGER_ANGLES,
    N_INCREMENT,
    N_POSE,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    camera_array,
    forward_kinematics,
    kernel_array,
    project_keypoints,
)
from handreplay.tracking.keypoint_fit import initial_pose, pose_log_likelihood
from handreplay.tracking.levenberg_marquardt import Damping, laplace_log_evidence, levenberg_marquardt
from handreplay.tracking.motion_model import MotionModel, MotionTables
from handreplay.tracking.pose_prior import PosePrior
from handreplay.tracking.prior_fusion import PriorFusion
from handreplay.tracking.resampling import stratified_systematic_resample
from handreplay.tracking.rotations import quat_multiply, quat_to_matrix, quat_to_rotvec
from handreplay.tracking.switching import SwitchingCriterion
from handreplay.tracking.tracker import (
    MODEL_FREE,
    Estimate,
    Observation,
    ParticleCloud,
    check_action_models,
)
from handreplay.tracking.tracker_settings import PFSettings, SettingsAttributes, configured, tracker_settings
from handreplay.tracking.views import (
    extrinsic_arrays,
    initial_pose_views,
    pose_in_camera,
    rig_increment_terms,
    view_cameras,
)

_ANGLE_LO = POSE_LOWER[7:]
_ANGLE_HI = POSE_UPPER[7:]
_N_GLOBAL = 6
_GN_DAMPING = 1e-3
_GAUSS_NEWTON = Damping(initial=_GN_DAMPING, decrease=1.0, increase=1.0, shift=0.0)
"""The mean shift's and the filter's Gauss-Newton: (H + 1e-3 diag(H)) delta = -g, every step taken."""
_DIAG = np.arange(N_INCREMENT)
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_NO_PRIOR = np.zeros(N_INCREMENT)
_ROW0 = np.zeros(1, dtype=np.int64)
_RESTART_PHASE = 0.1


def _logsumexp(x: np.ndarray) -> float:
    if x.size == 0:
        return -np.inf
    c = float(x.max())
    if not np.isfinite(c):
        return c
    return c + float(np.log(np.exp(x - c).sum()))


class ParticleFilter(SettingsAttributes):
    """Particle filter tracker (``pf`` with action models, ``pf-free`` without); see the module docstring.

    Its settings are ``config`` (``PFSettings``: ``settings`` with the keyword ``overrides`` applied,
    e.g. ``ParticleFilter(camera, shape, None, rng, n_particles=300)``), read as attributes.
    """

    def __init__(
        self,
        camera: Camera,
        shape: HandShape,
        models: Mapping[str, MotionModel] | None,
        rng: np.random.Generator,
        *,
        name: str | None = None,
        pose_prior: PosePrior | None = None,
        settings: PFSettings | None = None,
        **overrides: Any,
    ) -> None:
        self.config = configured(PFSettings, settings, overrides)
        models = check_action_models(models)
        # What the settings cannot check alone (PFSettings checks each): against the models and the pose prior.
        if models and self.prior == "filter" and pose_prior is None:
            raise ValueError("prior='filter' needs the priors' pose prior (a priors file of format 2; "
                             "prior='thesis' runs without)")
        for key, model in models.items():
            if model.n_components + 1 > N_FINGER_ANGLES:
                raise ValueError(f"model {key!r} has {model.n_components} latent dimensions; at most 19 fit")
        if not 0.0 <= self.p_enter * max(len(models), 1) <= 1.0:
            raise ValueError(f"p_enter times the number of actions must be in [0, 1], got {self.p_enter!r}")
        if not 0.0 <= self.model_floor * (len(models) + 1) <= 1.0:
            raise ValueError(f"model_floor times the number of models must be in [0, 1], got {self.model_floor!r}")
        self.camera = camera
        self.shape = shape
        self.models = models
        self.rng = rng
        self.name = name if name is not None else ("pf" if models else "pf-free")
        self.model_names: tuple[str, ...] = (MODEL_FREE, *models)
        self.pose_prior = pose_prior
        self.ancestors: np.ndarray | None = None
        """Per particle of the latest cloud, the index of its parent in the previous cloud."""

    def settings(self) -> dict[str, object]:
        """Every setting that changes the output (JSON-serialisable): ``config``'s, where in effect."""
        return tracker_settings(self.name, self.model_names[1:], self.config)

    # ------------------------------------------------------------------ set-up

    def _build_tables(self) -> None:
        """Stack the models for batched evaluation (``motion_model.MotionTables``); the dynamics precisions."""
        models = list(self.models.values())
        self._tables = MotionTables(models)
        self._q, self._F, self._n_frames, self._q_of = self._tables.q, self._tables.F, self._tables.n_frames, self._tables.q_of
        self._rows = self._tables.rows
        # Dynamics precision in each model's shift coordinates (26, padded; see _shift).
        P = np.empty((len(models) + 1, N_INCREMENT))
        P[:, 0:3] = 1.0 / self.sigma_translation**2
        P[:, 3:6] = 1.0 / self.sigma_rotation**2
        P[0, 6:] = 1.0 / self.sigma_angle**2
        sigma_mu = max(self.phase_rate * self.phase_rate_spread, 1e-3)
        P[1:, 6] = 1.0 / sigma_mu**2
        P[1:, 7:] = 1.0 / self.sigma_latent**2
        self._P = P
        self._sd_global = np.sqrt(1.0 / P[0, :_N_GLOBAL])
        # Per model, which shift coordinates are latent (lat) and which are used at all (keep).
        self._lat = np.zeros((len(models) + 1, N_INCREMENT))
        self._keep = np.ones((len(models) + 1, N_INCREMENT))
        for k in range(1, len(models) + 1):
            self._lat[k, 7 : 7 + self._q_of[k]] = 1.0
            self._keep[k, 7 + self._q_of[k] :] = 0.0
        self._build_entry_grid(models)

    def _build_entry_grid(self, models: list[MotionModel]) -> None:
        """Per action, its PPCA density of the angles at phases on a grid over [0, ``entry_phase``] (eq. 3.5).

        Stores the means (K, G, 20), the inverse covariances (B B^T + sigma2 I)^-1 (K, G, 20, 20)
        and log determinants (K, G), so matching one posture to every action is one product.
        """
        F = max((m.n_frames for m in models), default=2)
        G = max(2, int(np.ceil(self.entry_phase * (F - 1) * 2)) + 1)
        self._entry_grid = np.linspace(0.0, self.entry_phase, G)
        K = len(models)
        self._entry_mean = np.zeros((K, G, N_FINGER_ANGLES))
        self._entry_icov = np.zeros((K, G, N_FINGER_ANGLES, N_FINGER_ANGLES))
        self._entry_logdet = np.zeros((K, G))
        for k, m in enumerate(models):
            mean, B = m.basis(self._entry_grid)
            C = B @ np.swapaxes(B, 1, 2) + m.sigma2 * np.eye(N_FINGER_ANGLES)
            self._entry_mean[k] = mean
            self._entry_icov[k] = np.linalg.inv(C)
            self._entry_logdet[k] = np.linalg.slogdet(C)[1]

    def _entry_phases(self, angles: np.ndarray) -> np.ndarray:
        """Per action, the grid phase in [0, ``entry_phase``] whose PPCA density of ``angles`` (20,) is highest (K,)."""
        r = angles - self._entry_mean
        maha = np.sum((r[:, :, None, :] @ self._entry_icov)[:, :, 0, :] * r, axis=2)
        return self._entry_grid[np.argmin(maha + self._entry_logdet, axis=1)]

    def _action_angles(self, mid: np.ndarray, mu: np.ndarray, a: np.ndarray) -> np.ndarray:
        """pose_k(mu, a) (n, 20) for action ids ``mid`` (n,), phases (n,), latents (n, q_max) (eq. 3.12)."""
        return self._tables.pose(mid, mu, a)

    # ------------------------------------------------------------------ Tracker protocol

    def start(self, observation: Observation) -> Estimate:
        """Spread the particles around ``keypoint_fit.initial_pose`` of the first frame, all free."""
        self._build_tables()
        if observation.views:  # every view's first frame: the side and depth they agree on
            x0 = initial_pose_views(observation, self.camera, self.shape, sigma_px=self.sigma_px)
        else:
            x0, _ = initial_pose(observation, self.camera, self.shape, sigma_px=self.sigma_px)
        n = self.n_particles
        self._criterion = SwitchingCriterion(self.model_names, self.switching)
        noise = self.init_spread * self.rng.standard_normal((n, N_INCREMENT))
        delta = noise * np.sqrt(1.0 / self._P[0])
        delta[0] = 0.0  # one particle exactly at the fit
        self._x = apply_increment(np.broadcast_to(x0, (n, N_POSE)), delta)
        self._x[:, 7:] = np.clip(self._x[:, 7:], _ANGLE_LO, _ANGLE_HI)
        self._mid = np.zeros(n, dtype=np.int64)
        self._mu = np.zeros(n)  # free particles carry phase 0 internally (NaN in the cloud)
        self._mu_prev = self._mu.copy()
        self._rate = np.full(n, self.phase_rate)
        self._a = np.zeros((n, self._q))
        self._logw = np.full(n, -np.log(n))
        self._optimum: dict[int, tuple[np.ndarray, float, np.ndarray]] = {0: (x0.copy(), 0.0, np.zeros(self._q))}
        self._free_angles = x0[7:].copy()
        self.ancestors = None
        self._entered = np.zeros(n, dtype=bool)
        self._laplace: np.ndarray | None = None
        self._fresh = True
        self._prior = None
        if self.models and self.prior == "filter":
            assert self.pose_prior is not None
            self._prior = PriorFusion(self.pose_prior, self.models, motion=self.global_motion, regime=self.regime,
                                      iterations=self.filter_iterations,
                                      prior_precision=self.shift_regularisation * self._P[0], step_aside=self.step_aside)
        return self._weigh_and_report(observation, np.zeros(len(self.model_names)))

    def relocate(self, pose: np.ndarray, shape: HandShape | None = None) -> None:
        """Continue the track from ``pose`` (27,), under ``shape`` when given, on the next step.

        The cloud moves so that the last estimate becomes ``pose``: every particle's global pose by
        the same rigid motion (and the models' last optima with it), free particles' angles by the
        same offset within the limits; models, phases, latents and weights stay. Used by
        ``tracking.supervisor`` to recover a lost track and to apply a new shape estimate.
        """
        if not hasattr(self, "_x"):
            raise RuntimeError("call start() before relocate()")
        if shape is not None:
            self.shape = shape
        pose = np.asarray(pose, dtype=float)
        old = self._estimate_pose
        dq = quat_multiply(pose[3:7], old[3:7] * _CONJ)  # rotation taking the old estimate to the new
        dq /= np.linalg.norm(dq)
        dangles = pose[7:] - old[7:]

        def moved(x: np.ndarray, free: np.ndarray) -> np.ndarray:
            x = np.array(x, dtype=float)
            R = quat_to_matrix(dq)
            x[..., 0:3] = pose[0:3] + (x[..., 0:3] - old[0:3]) @ R.T
            q = quat_multiply(np.broadcast_to(dq, x[..., 3:7].shape), x[..., 3:7])
            x[..., 3:7] = q / np.linalg.norm(q, axis=-1, keepdims=True)
            x[..., 7:] = np.where(free[..., None], np.clip(x[..., 7:] + dangles, _ANGLE_LO, _ANGLE_HI), x[..., 7:])
            return x

        self._x = moved(self._x, self._mid == 0)
        self._optimum = {m: (moved(p, np.array(m == 0)), mu, a) for m, (p, mu, a) in self._optimum.items()}
        self._free_angles = np.clip(self._free_angles + dangles, _ANGLE_LO, _ANGLE_HI)
        self._estimate_pose: np.ndarray = pose.copy()
        if self._prior is not None:
            self._prior.relocate(pose)

    def step(self, observation: Observation) -> Estimate:
        if not hasattr(self, "_x"):
            raise RuntimeError("call start() before step()")
        self.ancestors = self._parents
        self._transitions()
        shift, pen = self._mean_shift(observation)
        self._propagate(shift)
        return self._weigh_and_report(observation, pen)

    # ------------------------------------------------------------------ one step

    def _transitions(self) -> None:
        """Completed actions become free; free particles enter action k with probability ``p_enter`` (``_entered``)."""
        was_free = self._mid == 0
        done = ~was_free & (self._mu >= 1.0)
        self._mid[done] = 0
        self._mu[done] = 0.0
        self._a[done] = 0.0
        K = len(self.model_names) - 1
        r = self.rng.random(self.n_particles)
        # A particle that just completed an action rests a frame before it may begin another.
        enter = np.flatnonzero(was_free & (r < K * self.p_enter)) if K else np.zeros(0, dtype=np.int64)
        self._entered = np.zeros(self.n_particles, dtype=bool)
        self._entered[enter] = True
        if enter.size:
            u = r[enter] / self.p_enter
            k = np.minimum(1 + u.astype(np.int64), K)
            # Given its action, the fractional part of u is uniform in [0, 1) and independent
            # of k: it places the entrant's phase about the phase where last frame's free
            # optimum best matches the action (the hand may be some way into the action
            # before the postures tell the actions apart).
            centre = self._entry_phases(self._free_angles)[k - 1]
            mu = np.clip(centre + self.entry_spread * (u - np.floor(u) - 0.5), 0.0, 1.0 - 1e-9)
            self._mid[enter] = k
            self._mu[enter] = mu
            # The latent that best explains the entrant's angles at its phase (PPCA posterior mean, eq. 3.6).
            self._a[enter] = self._tables.posterior_latent(k, mu, self._x[enter, 7:])
            self._x[enter, 7:] = self._action_angles(k, mu, self._a[enter])
        self._mu_prev = self._mu.copy()

    def _propagate(self, shift: np.ndarray) -> None:
        """Dynamics plus each model's mean shift ``shift`` (K + 1, 26) in one move of every particle.

        Global pose and free angles: random walk; action: the phase advances by a positive
        log-normal step (not in the frame a particle enters), the latent takes an AR(1) step.
        """
        mid = self._mid
        n = self.n_particles
        n_free = int(np.count_nonzero(mid == 0))
        # One call draws every normal number of the step (drawing is the dearest part of the
        # dynamics): global pose for all, then free angles, then phase and latent noise.
        e = self.rng.standard_normal(n * _N_GLOBAL + n_free * N_FINGER_ANGLES + (n - n_free) * (1 + self._q))
        # Each action particle has its own phase rate: drawn log-normal when it enters (from the
        # phase draw, which the entry frame does not use), then a slow log-normal walk, so the
        # cloud holds fast and slow executions and the weights pick; the phase never runs
        # backwards (a negative shift stops at last frame's phase). See kernels.particle.pf_dynamics.
        x = np.empty_like(self._x)
        kernels.particle.pf_dynamics(self._x, mid, self._mu, self._mu_prev, self._rate, self._a, self._entered, e,
                                     np.ascontiguousarray(shift, dtype=float), self._sd_global, self.sigma_angle,
                                     self.phase_rate, self.phase_rate_spread, self.rate_jitter, self.sigma_latent,
                                     _ANGLE_LO, _ANGLE_HI, self._rows, self._n_frames, self._F, x)
        self._x = x

    def _predicted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each present model's predicted mean particle: ids (M,), poses (M, 27), mu (M,), a (M, q), phase rate (M,)."""
        wn, mass = self._per_model(self._logw)
        ids = np.flatnonzero(np.isfinite(mass))
        x, mu, a = self._model_means(wn, ids)
        rate = ((self._mid[None, :] == ids[:, None]) * wn) @ self._rate
        act = ids > 0
        if act.any():
            mu[act] = np.minimum(mu[act] + rate[act], 1.0)
            x[act, 7:] = self._action_angles(ids[act], mu[act], a[act])
        return ids, x, mu, a, rate

    def _mean_shift(self, observation: Observation) -> tuple[np.ndarray, np.ndarray]:
        """Per model: the shift (K + 1, 26) of its particles and the log importance correction (K + 1,)."""
        shift = np.zeros((len(self.model_names), N_INCREMENT))
        pen = np.zeros(len(self.model_names))
        self._laplace = None
        self._fresh = False
        if self.shift_iterations == 0 or _n_visible(observation) == 0:
            return shift, pen  # (before the prediction, which only the shift uses: empty frames cost little)
        ids, x0, mu0, a0, rate = self._predicted()
        if ids.size == 0:
            return shift, pen
        # Start from last frame's optimum where the model had one (already converged), else the mean.
        x, mu, a = x0.copy(), mu0.copy(), a0.copy()
        for j, m in enumerate(ids):
            if m in self._optimum:
                xo, muo, ao = self._optimum[m]
                if m and abs(muo + rate[j] - mu0[j]) > _RESTART_PHASE:
                    continue  # the cloud moved on (new entrants): its mean is the better start
                x[j], mu[j], a[j] = xo, (min(muo + rate[j], 1.0) if m else muo), ao
        act = ids > 0
        if act.any():
            x[act, 7:] = self._action_angles(ids[act], mu[act], a[act])
        delta, x, mu, a, data, H = self._gauss_newton(observation, ids, x0, mu0, a0, x, mu, a, self.shift_iterations)
        self._prediction = (ids, x0, mu0, a0, delta)
        self._optimum = {int(m): (x[j], mu[j], a[j]) for j, m in enumerate(ids)}
        self._fresh = True
        if 0 in self._optimum:
            self._free_angles = self._optimum[0][0][7:]
        assert delta is not None  # _gauss_newton returns the step it took from the prediction
        shift[ids] = delta
        laplace = np.full(len(self.model_names), -np.inf)
        laplace[ids] = self._laplace_evidence(ids, delta, data, H)
        self._laplace = laplace
        if self.shift_cost:
            pen[ids] = -0.5 * np.sum(self._P[ids] * delta * delta, axis=1)
        return shift, pen

    def _refined(self, observation: Observation, m: int, x: np.ndarray, mu: float, a: np.ndarray
                 ) -> tuple[np.ndarray, float, np.ndarray]:
        """Model m's optimum after ``refine_estimate`` more Gauss-Newton steps of the mean-shift objective."""
        ids, x0, mu0, a0, delta = self._prediction
        j = int(np.flatnonzero(ids == m)[0])
        sl = slice(j, j + 1)
        assert delta is not None
        _, xs, mus, As, _, _ = self._gauss_newton(observation, ids[sl], x0[sl], mu0[sl], a0[sl], x[None], np.array([mu]),
                                                  a[None], self.refine_estimate, delta=delta[sl], offset=False)
        return xs[0], float(mus[0]), As[0]

    def _laplace_evidence(self, ids: np.ndarray, delta: np.ndarray, data: np.ndarray, H: np.ndarray) -> np.ndarray:
        """Laplace approximation of log p(z_t | model, past) at each model's mean-shift optimum (M,).

        log Z ~ -E(x*) - delta^T P delta / 2 - log det(I + P^-1 H) / 2, with E the robust
        keypoint cost at the optimum, delta its offset from the prediction, P the dynamics
        precision and H the Gauss-Newton Hessian of E (MacKay 2003, ch. 27). The log
        determinant is the Occam factor: free motion, with 20 angles to fit, pays for its
        freedom, where a particle average of clouds moved to the data by the mean shift
        would not (see the module docstring).
        """
        keep = self._keep[ids]
        P = np.where(keep > 0, self._P[ids], 1.0)
        A = H * (keep[:, :, None] * keep[:, None, :])
        A[:, _DIAG, _DIAG] += P
        objective = data + 0.5 * np.sum(keep * self._P[ids] * delta * delta, axis=1)
        return laplace_log_evidence(objective, A, np.sum(np.log(P), axis=1))

    def _offset(self, ids: np.ndarray, x0: np.ndarray, mu0: np.ndarray, a0: np.ndarray, x: np.ndarray, mu: np.ndarray,
                a: np.ndarray) -> np.ndarray:
        """Increment (M, 26) from (x0, mu0, a0) to (x, mu, a) in each model's shift coordinates."""
        d = np.zeros((ids.size, N_INCREMENT))
        d[:, 0:3] = x[:, 0:3] - x0[:, 0:3]
        d[:, 3:6] = quat_to_rotvec(quat_multiply(x[:, 3:7], x0[:, 3:7] * _CONJ))
        free = ids == 0
        d[free, 6:] = x[free, 7:] - x0[free, 7:]
        act = ~free
        d[act, 6] = mu[act] - mu0[act]
        d[act, 7 : 7 + self._q] = a[act] - a0[act]
        return d

    def _gauss_newton(self, observation: Observation, ids: np.ndarray, x0: np.ndarray, mu0: np.ndarray,
                      a0: np.ndarray, x: np.ndarray, mu: np.ndarray, a: np.ndarray, iterations: int, *,
                      delta: np.ndarray | None = None, offset: bool = True
                      ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Damped Gauss-Newton on  sum_j c_j log(1 + e_j) + lambda delta^T P delta / 2 + |a|^2 / 2  per model.

        delta is the increment from the predicted mean (x0, mu0, a0), lambda
        ``shift_regularisation``. Coordinates (26, padded): [dt, rotation vector, 20 angle
        steps] for free motion, [dt, rotation vector, d mu, d a, 0...] for an action.
        Starts at (x, mu, a) and takes ``iterations`` (>= 1) steps; returns the best iterate
        (the start counts, so the cost never rises): its increment from the prediction
        (M, 26), pose (M, 27), mu (M,), a (M, q), its robust keypoint cost (M,), and the
        Gauss-Newton Hessian of that cost (M, 26, 26) at the last linearisation. ``delta``:
        the start's increment from the prediction where the caller has it; ``offset=False``
        returns None for the increment (only the pose is wanted). Solved by
        ``levenberg_marquardt`` in its Gauss-Newton mode (fixed damping ``_GN_DAMPING`` of the
        data's curvature, every step taken, the best iterate kept).
        """
        z, conf = observation.keypoints, observation.confidence
        s2 = self.sigma_px * self.sigma_px
        M = ids.size
        P = self._P[ids] * self.shift_regularisation
        lat, keep = self._lat[ids], self._keep[ids]
        is_act = ids > 0
        angle_keep = np.zeros((M, N_INCREMENT))
        angle_keep[~is_act] = 1.0
        angle_keep[:, :_N_GLOBAL] = 1.0
        q = self._q
        if delta is None:
            delta = self._offset(ids, x0, mu0, a0, x, mu, a)
        # State of each model's problem: pose (27), mu, a (q), and the increment from the prediction (26).
        ia, idl = N_POSE + 1, N_POSE + 1 + q
        X = np.concatenate([x, mu[:, None], a, delta], axis=1)
        H_data = np.zeros((M, N_INCREMENT, N_INCREMENT))

        kin, cam = self.shape._kin, camera_array(self.camera)

        def terms(X: np.ndarray, rows: np.ndarray, want: bool) -> tuple[np.ndarray, ...]:
            """The objective (m,) and, with ``want``, gradient, Hessian and damping diagonal (kernels.particle.pf_shift_terms)."""
            m = len(rows)
            out = np.empty(m), np.empty((m, N_INCREMENT)), np.empty((m, N_INCREMENT, N_INCREMENT)), np.empty((m, N_INCREMENT))
            Hd = np.empty((m, N_INCREMENT, N_INCREMENT))
            kernels.particle.pf_shift_terms(np.ascontiguousarray(X), ids[rows], q, kin.E, kin.L, kin.T, kin.has_tilt, cam, z,
                                            conf, s2, self._rows, self._n_frames, self._F, P[rows], lat[rows], want, *out, Hd)
            if observation.views:
                self._add_view_shift_terms(observation, X, ids[rows], want, out, Hd)
            if want:
                H_data[rows] = Hd
            return out

        def robust(X: np.ndarray) -> np.ndarray:
            d = project_keypoints(X[:, :N_POSE], self.camera, self.shape) - z
            cost = np.log1p(np.sum(d * d, axis=2) / s2) @ conf
            if observation.views:
                cost = cost - self._views_log_likelihood(X[:, :N_POSE], observation, log1p=True)
            return cost

        def cost(X: np.ndarray, rows: np.ndarray) -> np.ndarray:
            return terms(X, rows, False)[0]

        def model(X: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, ...]:
            return terms(X, rows, True)[1:]

        def step(X: np.ndarray, dstep: np.ndarray, rows: np.ndarray) -> np.ndarray:
            out = X.copy()
            xs = apply_increment(X[:, :N_POSE], dstep * angle_keep[rows])
            xs[:, 7:] = np.minimum(np.maximum(xs[:, 7:], _ANGLE_LO), _ANGLE_HI)
            act = np.flatnonzero(is_act[rows])
            if act.size:
                out[act, N_POSE] = np.clip(X[act, N_POSE] + dstep[act, 6], 0.0, 1.0)
                out[act, ia:idl] = X[act, ia:idl] + dstep[act, 7 : 7 + q]
                xs[act, 7:] = self._action_angles(ids[rows[act]], out[act, N_POSE], out[act, ia:idl])
            out[:, :N_POSE] = xs
            out[:, idl:] = X[:, idl:] + dstep  # the summed steps (the prior is on them)
            return out

        best = levenberg_marquardt(X, cost, model, step, damping=_GAUSS_NEWTON, max_iterations=iterations,
                                   monotone=False, fixed=keep == 0.0).x
        x, mu, a = best[:, :N_POSE].copy(), best[:, N_POSE].copy(), best[:, ia:idl].copy()
        # Clipping (limits, mu in [0, 1]) makes the summed steps drift from the pose reached.
        return (self._offset(ids, x0, mu0, a0, x, mu, a) if offset else None), x, mu, a, robust(best), H_data

    def _per_model(self, logw: np.ndarray, *more: np.ndarray) -> tuple[np.ndarray, ...]:
        """Weights normalised within each particle's model (N,) and each model's log mass (K + 1,), -inf if empty.

        Each further log-weight vector in ``more`` adds its models' log masses to the result.
        """
        K1 = len(self.model_names)
        wn = np.empty(logw.shape[0])
        masses = [kernels.particle.model_log_mass(logw, self._mid, K1, wn)]
        scratch = np.empty(logw.shape[0])
        masses += [kernels.particle.model_log_mass(np.ascontiguousarray(L, dtype=float), self._mid, K1, scratch) for L in more]
        return (wn, *masses)

    def _model_means(self, wn: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Weighted mean pose (M, 27), phase (M,) and latent (M, q) of the particles of models ``ids``.

        Quaternions are sign-aligned to the heaviest particle's, averaged and normalised.
        """
        A = (self._mid[None, :] == ids[:, None]) * wn[None, :]
        q = self._x[:, 3:7]
        ref = q[int(np.argmax(self._logw))]
        sign = np.where(q @ ref < 0.0, -1.0, 1.0)
        x = A @ self._x
        qm = A @ (q * sign[:, None])
        qm /= np.linalg.norm(qm, axis=1, keepdims=True)
        x[:, 3:7] = np.where(qm[:, :1] < 0, -qm, qm)
        return x, A @ self._mu, A @ self._a

    def _weigh_and_report(self, observation: Observation, pen: np.ndarray) -> Estimate:
        if observation.n_visible:
            ll = pose_log_likelihood(self._x, observation, self.camera, self.shape, self.sigma_px)
        else:  # what the likelihood is with nothing observed (an empty sum, negated), without projecting the cloud
            ll = np.full(self.n_particles, -0.0)
        if observation.views:  # every further view's keypoints: independent given the pose, their log-likelihoods add
            ll = ll + self._views_log_likelihood(self._x, observation)
        pred = self._logw
        lw = pred + ll + pen[self._mid]
        wn, mass, pred_mass = self._per_model(lw, pred)
        present = np.isfinite(mass)
        ev = np.where(present, mass - np.where(present, pred_mass, 0.0), -np.inf)
        if self.evidence == "laplace" and self._laplace is not None:
            ev = np.where(present, self._laplace, -np.inf)
        evidence = dict(zip(self.model_names, ev.tolist()))
        total = _logsumexp(mass[present])
        self._logw = lw - total
        w = np.exp(self._logw)
        w /= w.sum()
        ess = float(1.0 / np.dot(w, w))  # resampling.effective_sample_size, without its input checks
        current = self.model_names.index(self._criterion.model)
        phase = float(np.dot(wn * (self._mid == current), self._mu)) if current and present[current] else None
        decision = self._criterion.update(evidence, phase=phase)
        chosen = self.model_names.index(decision.model)
        if not present[chosen]:
            # The decided model has lost its particles: report the heaviest model instead.
            chosen = int(np.argmax(mass))
        if self.estimate == "optimum" and self._fresh and chosen in self._optimum:
            pose, mu, a = self._optimum[chosen]
            if self.refine_estimate and _n_visible(observation) and hasattr(self, "_prediction"):
                pose, mu, a = self._refined(observation, chosen, pose, mu, a)
        else:
            pose, mu, a = (v[0] for v in self._model_means(wn, np.array([chosen])))
        step = None
        if self._prior is not None and _n_visible(observation):
            phases = {name: (float(np.dot(wn * (self._mid == k), self._mu)) if present[k] else float("nan"))
                      for k, name in enumerate(self.model_names) if k}
            step = self._filtered(observation, pose, decision, phases)
            pose = step.pose
        self._estimate_pose = np.array(pose, dtype=float)
        joints = forward_kinematics(pose, self.shape)
        act = self._mid > 0
        latents = np.where(act[:, None] & (np.arange(self._q)[None, :] < self._q_of[self._mid][:, None]), self._a, np.nan)
        resample = bool(ess < self.ess_threshold * self.n_particles)
        cloud = ParticleCloud(
            poses=self._x.copy(),
            weights=w,
            model_ids=self._mid.copy(),
            phases=np.where(act, self._mu, np.nan),
            latents=latents,
            ess=ess,
            resampled=resample,
        )
        estimate = Estimate(
            pose=pose,
            joints=joints,
            keypoints=self.camera.project(joints),
            model=self.model_names[chosen],
            phase=float(mu) if chosen else float("nan"),
            latent=a[: self._q_of[chosen]].copy() if chosen else np.zeros(0),
            decision=decision,
            particles=cloud,
            prior_step=step,
        )
        if resample:
            self._resample(wn, mass)
        else:
            self._parents = np.arange(self.n_particles)
        return estimate

    def _filtered(self, observation: Observation, pose: np.ndarray, decision, phases: dict[str, float]):
        """One step of the learnt prior's filter on the estimate (``tracking.prior_fusion``).

        The filter's data point x* is a least-squares keypoint fit with confidence-cubed weights
        (as ``lm``'s free fit; the filter's variance factor calibrates their scale): from the
        estimate and from the filter's prediction, ``filter_refine`` Gauss-Newton steps each, held
        to their start with the mean shift's precision, and the fit with the lower keypoint cost
        wins. The estimate alone, one step from the cloud's mean, is no data optimum (the variance
        factor needs one) and often sits in another basin (a flipped finger) than the track;
        the prediction continues the track as lm's free fit continues from its last solution.
        """
        assert self._prior is not None
        if observation.views:
            return self._filtered_views(observation, pose, decision, phases)
        vis = np.flatnonzero(observation.visible)
        scale = np.repeat(observation.confidence[vis] ** 1.5 / self.sigma_px, 2)
        z = observation.keypoints[vis].ravel()
        P0 = self.shift_regularisation * self._P[0]
        kin, cam = self.shape._kin, camera_array(self.camera)

        def linearize(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            """The data's H = J^T J (26, 26) and g = J^T r (26,) at a pose (27,) (``kernels.particle.pf_refine_terms``)."""
            x = kernel_array(x)[None]
            cost, rr, g, H = np.empty(1), np.empty(1), np.empty((1, N_INCREMENT)), np.empty((1, N_INCREMENT, N_INCREMENT))
            kernels.particle.pf_refine_terms(x, x, _ROW0, kin.E, kin.L, kin.T, kin.has_tilt, cam, vis, scale, z, _NO_PRIOR,
                                             True, cost, g, H, rr)
            return H[0], g[0]

        starts = [pose]
        if self._prior.started:
            starts.append(self._prior.filter.predict(None)[0])
        fits = self._refine(np.array(starts), vis, scale, z, P0)
        best = min(fits, key=lambda f: f[4])
        # A finger in a wrong basin (a flexion flip) misses its keypoints by far: restart it from
        # the middle of its range, as lm's free fit does, and keep the lower keypoint cost.
        uv = project_keypoints(best[1], self.camera, self.shape)[vis]
        err = np.linalg.norm(uv - observation.keypoints[vis], axis=1)
        far = vis[(err > self.restart_px) & (vis > 0)]
        if far.size:
            bad = np.unique((far - 1) // 4)
            x0 = best[1].copy()
            idx = (4 * bad[:, None] + np.arange(4)).ravel()
            x0[7 + idx] = 0.5 * (_ANGLE_LO[idx] + _ANGLE_HI[idx])
            (retry,) = self._refine(x0[None], vis, scale, z, P0)
            if retry[4] < best[4]:
                best = retry
        _, x, H, g, rr = best
        return self._prior.step(x, H, g, rr, scale.size, decided=decision.model, posterior=decision.posterior,
                                phases=phases, linearize=linearize)

    def _refine(self, starts: np.ndarray, vis: np.ndarray, scale: np.ndarray, z: np.ndarray,
                P0: np.ndarray) -> list[tuple]:
        """Per start (m, 27): (cost, pose, H, g, |r|^2) of the best of ``filter_refine`` damped Gauss-Newton
        steps on 1/2 |r|^2 + 1/2 d^T P0 d (d: the increment from the start; r = scale (u_vis - z) the
        weighted residuals of the visible keypoints ``vis``), each start on its own; H, g the data terms
        (J^T J, J^T r) at that pose. Compiled (``kernels.particle.pf_refine``); the reference is
        ``tests/reference/particle_filter.refine``."""
        kin = self.shape._kin
        m = len(starts)
        x, cost, g, H, rr = (np.empty((m, N_POSE)), np.empty(m), np.empty((m, N_INCREMENT)),
                             np.empty((m, N_INCREMENT, N_INCREMENT)), np.empty(m))
        kernels.particle.pf_refine(kernel_array(starts), self.filter_refine, kin.E, kin.L, kin.T, kin.has_tilt,
                                   camera_array(self.camera), vis, scale, z, P0, _ANGLE_LO, _ANGLE_HI, _GAUSS_NEWTON.initial,
                                   _GAUSS_NEWTON.shift, x, cost, g, H, rr)
        return [(float(c), xi, Hi, gi, float(r)) for c, xi, Hi, gi, r in zip(cost, x, H, g, rr)]

    # ------------------------------------------------------------------ several cameras (tracking.views)

    def _views_log_likelihood(self, poses: np.ndarray, observation: Observation, log1p: bool = False) -> np.ndarray:
        """The further views' summed keypoint log-likelihood (N,) of rig-frame poses (N, 27) (camera 0's excluded).

        ``log1p``: with ``np.log1p`` on projected pixels, as the mean shift's ``robust`` cost has it."""
        total = np.zeros(len(poses))
        s2 = self.sigma_px * self.sigma_px
        for rc, view in zip(view_cameras(self.camera, observation)[1:], observation.views):
            seen = pose_in_camera(poses, rc)
            if log1p:
                d = project_keypoints(seen, rc.camera, self.shape) - view.keypoints
                total -= np.log1p(np.sum(d * d, axis=2) / s2) @ view.confidence
            else:
                total += pose_log_likelihood(seen, view, rc.camera, self.shape, self.sigma_px)
        return total

    def _add_view_shift_terms(self, observation: Observation, X: np.ndarray, ids: np.ndarray, want: bool,
                              out: tuple[np.ndarray, ...], Hd: np.ndarray) -> None:
        """Add the further views' data terms to the mean shift's (``kernels.particle.pf_shift_terms`` outputs ``out``
        and the data Hessian ``Hd``): each view's kernel call on the poses as its camera sees them, with no prior
        (camera 0's call holds it), its gradient and Hessian mapped back to the rig-frame increment."""
        kin = self.shape._kin
        m = len(X)
        s2 = self.sigma_px * self.sigma_px
        none = np.zeros((m, N_INCREMENT))
        for rc, view in zip(view_cameras(self.camera, observation)[1:], observation.views):
            Xc = np.array(X)
            Xc[:, :N_POSE] = pose_in_camera(X[:, :N_POSE], rc)
            part = np.empty(m), np.empty((m, N_INCREMENT)), np.empty((m, N_INCREMENT, N_INCREMENT)), np.empty((m, N_INCREMENT))
            Hv = np.empty((m, N_INCREMENT, N_INCREMENT))
            kernels.particle.pf_shift_terms(np.ascontiguousarray(Xc), ids, self._q, kin.E, kin.L, kin.T, kin.has_tilt,
                                            camera_array(rc.camera), view.keypoints, view.confidence, s2, self._rows,
                                            self._n_frames, self._F, none, none, want, *part, Hv)
            out[0][:] += part[0]
            if want:
                g, H = rig_increment_terms(part[1], Hv, rc)
                out[1][:] += g
                out[2][:] += H
                out[3][:] += np.einsum("mii->mi", H)
                Hd += H

    def _filtered_views(self, observation: Observation, pose: np.ndarray, decision, phases: dict[str, float]):
        """``_filtered`` over every view: the refinement's and the filter's data terms stacked over the cameras
        (``kernels.particle.views_refine``; the reference is ``tests/reference/particle_filter_views``). The
        single view's restart of a finger in a wrong basin is left out: a second view seldom shows the same flip."""
        assert self._prior is not None
        data = self._view_data(observation)
        kin = self.shape._kin
        P0 = self.shift_regularisation * self._P[0]

        def linearize(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            x = kernel_array(x)[None]
            g, H = np.empty(N_INCREMENT), np.empty((N_INCREMENT, N_INCREMENT))
            kernels.particle.views_refine_terms(x, x, kin.E, kin.L, kin.T, kin.has_tilt, *data, _NO_PRIOR, True, g, H)
            return H, g

        starts = [pose]
        if self._prior.started:
            starts.append(self._prior.filter.predict(None)[0])
        m = len(starts)
        x, cost, g, H, rr = (np.empty((m, N_POSE)), np.empty(m), np.empty((m, N_INCREMENT)),
                             np.empty((m, N_INCREMENT, N_INCREMENT)), np.empty(m))
        kernels.particle.views_refine(kernel_array(np.array(starts)), self.filter_refine, kin.E, kin.L, kin.T, kin.has_tilt,
                                   *data, P0, _ANGLE_LO, _ANGLE_HI, _GAUSS_NEWTON.initial, _GAUSS_NEWTON.shift,
                                   x, cost, g, H, rr)
        best = int(np.argmin(cost))
        n_data = 2 * int(data[-3].size)
        return self._prior.step(x[best], H[best], g[best], float(rr[best]), n_data, decided=decision.model,
                                posterior=decision.posterior, phases=phases, linearize=linearize)

    def _view_data(self, observation: Observation) -> tuple[np.ndarray, ...]:
        """Every view's cameras, extrinsics and weighted visible keypoints as ``kernels.particle.views_refine`` takes them."""
        cameras = view_cameras(self.camera, observation)
        vis = [np.flatnonzero(view.visible) for view in observation.all_views]
        scale = np.concatenate([np.repeat(view.confidence[v] ** 1.5 / self.sigma_px, 2)
                                for view, v in zip(observation.all_views, vis)])
        z = np.concatenate([view.keypoints[v].ravel() for view, v in zip(observation.all_views, vis)])
        offsets = np.concatenate([[0], np.cumsum([len(v) for v in vis])]).astype(np.int64)
        cams = np.array([camera_array(c.camera) for c in cameras])
        Rs, ts, lefts, Bs = extrinsic_arrays(cameras)
        return (cams, Rs, ts, lefts, Bs, np.ascontiguousarray(np.swapaxes(Bs, 1, 2)), offsets,
                np.concatenate(vis).astype(np.int64), scale, z)

    def _resample(self, wn: np.ndarray, logmass: np.ndarray) -> None:
        """Systematic resampling within each model; every model with particles keeps ``model_floor`` N.

        Model m gets n_m copies of weight W_m / n_m each (W_m its mass), n_m = floor + its
        share of the rest by mass (largest remainder), so the weighted cloud is unchanged
        in expectation while no model that has particles loses them all.
        """
        n = self.n_particles
        u = float(self.rng.random())
        present = np.flatnonzero(np.isfinite(logmass))
        mass = np.exp(logmass[present] - logmass[present].max())
        floor = min(int(np.ceil(self.model_floor * n)), n // present.size)
        counts = np.zeros(logmass.size, dtype=np.int64)
        counts[present] = _allocate(mass / mass.sum(), n - floor * present.size) + floor
        parents = stratified_systematic_resample(wn, self._mid, counts, u)
        logw = (logmass[present] - np.log(counts[present]))[np.searchsorted(present, self._mid[parents])]
        self._logw = logw - _logsumexp(logw)
        self._x = self._x[parents]
        self._mid = self._mid[parents]
        self._mu = self._mu[parents]
        self._rate = self._rate[parents]
        self._a = self._a[parents]
        self._parents = parents


def _n_visible(observation: Observation) -> int:
    """Keypoints visible in any camera (camera 0's count for one camera)."""
    if not observation.views:
        return observation.n_visible
    return sum(view.n_visible for view in observation.all_views)


def _allocate(share: np.ndarray, n: int) -> np.ndarray:
    """Split n among strata in proportion to ``share`` (sums to one; largest remainder, ties to the lower index)."""
    exact = share * n
    counts = np.floor(exact).astype(np.int64)
    rest = n - int(counts.sum())
    if rest > 0:
        order = np.argsort(-(exact - counts), kind="stable")
        counts[order[:rest]] += 1
    return counts


__all__ = ["ParticleFilter"]
