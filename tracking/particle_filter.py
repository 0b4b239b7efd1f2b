"""Particle filter over (model, global pose, free angles or phase + latent): ``pf`` and ``pf-free``.

A particle is free (model 0: global pose and 20 free finger angles) or performs action k
(global pose, phase mu in [0, 1] and latent a; its angles are ``pose_k(mu, a)``, eq. 3.12).
One step (thesis 5.3, with an optimisation-informed proposal):

1. Transitions. An action particle that reached mu = 1 last frame becomes free with its
   angles ``pose_k(1, a)``; a free particle enters action k with probability ``p_enter``
   a frame, at a phase uniform in [0, ``entry_phase``) and with the latent that best
   explains its current angles at that phase (the PPCA posterior mean, eq. 3.6).
2. Dynamics. Global pose: random walk (translation ``sigma_translation``, rotation vector
   ``sigma_rotation``). Free angles: random walk ``sigma_angle`` within the joint limits.
   Action: mu_t = mu_{t-1} + r exp(s eps) (always positive: an action once begun only
   advances, r = ``phase_rate``, s = ``phase_rate_spread``); a_t = sqrt(1 - s_a^2) a_{t-1}
   + s_a eps, an AR(1) walk whose stationary law is the PPCA prior N(0, I).
3. Mean shift (Shan et al. 2007, "Real-time hand tracking using a mean shift embedded
   particle filter"). Each model's weighted-mean particle takes ``shift_iterations``
   damped Gauss-Newton steps on the robust keypoint cost plus the dynamics prior
   (free: 26-DoF local increment; action: global pose, mu and a through
   ``MotionModel.pose_jacobian``), and the model's particles move by the result.
   The Gauss-Newton objective holds the step to the prediction with ``shift_regularisation``
   times the dynamics precision P. Moving a cloud by delta changes the proposal; with
   ``shift_cost`` each of the model's weights takes the expected importance correction
   log p/q = -delta^T P delta / 2. Off by default: on the demo it cut the recognised action
   frames from 0.54 to 0.25, because a diffuse action cloud (entrants of many phases) needs
   large shifts and the penalty starves it.
4. Weights: w_i ~ w_{i,t-1} p(z_t | x_i) with the shared robust, confidence-weighted
   ``keypoint_fit.log_likelihood``. A model's evidence (fed to the switching criterion)
   is the particle estimate of p(z_t | model, z_1:t-1): the log of the predicted-weight
   mean likelihood of its particles (-inf when it has none).
5. Estimate from the particles of the model the switching criterion decides (weighted
   mean; quaternions sign-aligned, averaged and normalised).
6. Resampling when ESS < ``ess_threshold`` N: systematic, per model, every model that has
   particles keeping at least ``model_floor`` N of them (weight W_m / n_m each, so the
   weighted cloud is unchanged in expectation); this keeps free motion and every
   entered action represented, so the criterion can always switch back.

``pf-free`` is the same filter with no models: free particles only.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from tracking.camera import Camera
from tracking.hand_model import (
    N_FINGER_ANGLES,
    N_INCREMENT,
    N_KEYPOINTS,
    N_POSE,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    forward_kinematics,
    project_keypoints,
    projected_jacobian_local,
)
from tracking.keypoint_fit import DEFAULT_SIGMA_PX, initial_pose, log_likelihood
from tracking.motion_model import MotionModel
from tracking.resampling import effective_sample_size, systematic_resample
from tracking.rotations import quat_multiply, quat_to_rotvec
from tracking.switching import SwitchingCriterion, SwitchingSettings
from tracking.tracker import MODEL_FREE, Estimate, Observation, ParticleCloud

_ANGLE_LO = POSE_LOWER[7:]
_ANGLE_HI = POSE_UPPER[7:]
_N_GLOBAL = 6
_GN_DAMPING = 1e-3
_DIAG = np.arange(N_INCREMENT)
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
_RESTART_PHASE = 0.1


def _logsumexp(x: np.ndarray) -> float:
    if x.size == 0:
        return -np.inf
    c = float(x.max())
    if not np.isfinite(c):
        return c
    return c + float(np.log(np.exp(x - c).sum()))


class ParticleFilter:
    """Particle filter tracker (``pf`` with action models, ``pf-free`` without); see the module docstring."""

    def __init__(
        self,
        camera: Camera,
        shape: HandShape,
        models: Mapping[str, MotionModel] | None,
        rng: np.random.Generator,
        *,
        name: str | None = None,
        n_particles: int = 1000,
        switching: SwitchingSettings | None = None,
        sigma_px: float = DEFAULT_SIGMA_PX,
        ess_threshold: float = 0.5,
        sigma_translation: float = 0.003,
        sigma_rotation: float = 0.03,
        sigma_angle: float = 0.04,
        phase_rate: float = 1.0 / 30.0,
        phase_rate_spread: float = 0.3,
        sigma_latent: float = 0.1,
        p_enter: float = 0.02,
        entry_phase: float = 0.1,
        shift_iterations: int = 1,
        shift_cost: bool = False,
        shift_regularisation: float = 0.01,
        model_floor: float = 0.05,
        init_spread: float = 1.0,
    ) -> None:
        models = dict(models or {})
        for key, model in models.items():
            if key == MODEL_FREE:
                raise ValueError(f"an action may not be called {MODEL_FREE!r}")
            if model.dim != N_FINGER_ANGLES:
                raise ValueError(f"model {key!r} has dimension {model.dim}, expected {N_FINGER_ANGLES} finger angles")
            if model.n_components + 1 > N_FINGER_ANGLES:
                raise ValueError(f"model {key!r} has {model.n_components} latent dimensions; at most 19 fit")
        if not isinstance(n_particles, (int, np.integer)) or n_particles < 2:
            raise ValueError(f"n_particles must be an integer >= 2, got {n_particles!r}")
        positive = {"sigma_px": sigma_px, "sigma_translation": sigma_translation, "sigma_rotation": sigma_rotation,
                        "sigma_angle": sigma_angle, "phase_rate": phase_rate, "init_spread": init_spread}
        for key, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be positive, got {value!r}")
        if not (np.isfinite(shift_regularisation) and shift_regularisation >= 0):
            raise ValueError(f"shift_regularisation must be >= 0, got {shift_regularisation!r}")
        if not (np.isfinite(phase_rate_spread) and phase_rate_spread >= 0):
            raise ValueError(f"phase_rate_spread must be >= 0, got {phase_rate_spread!r}")
        if not 0.0 < sigma_latent < 1.0:
            raise ValueError(f"sigma_latent must be in (0, 1), got {sigma_latent!r}")
        if not 0.0 <= ess_threshold <= 1.0:
            raise ValueError(f"ess_threshold must be in [0, 1], got {ess_threshold!r}")
        if not 0.0 <= p_enter * max(len(models), 1) <= 1.0:
            raise ValueError(f"p_enter times the number of actions must be in [0, 1], got {p_enter!r}")
        if not 0.0 <= entry_phase < 1.0:
            raise ValueError(f"entry_phase must be in [0, 1), got {entry_phase!r}")
        if not isinstance(shift_iterations, (int, np.integer)) or shift_iterations < 0:
            raise ValueError(f"shift_iterations must be an integer >= 0, got {shift_iterations!r}")
        if not 0.0 <= model_floor * (len(models) + 1) <= 1.0:
            raise ValueError(f"model_floor times the number of models must be in [0, 1], got {model_floor!r}")
        self.camera = camera
        self.shape = shape
        self.models = models
        self.rng = rng
        self.name = name if name is not None else ("pf" if models else "pf-free")
        self.model_names: tuple[str, ...] = (MODEL_FREE, *models)
        self.n_particles = int(n_particles)
        self.switching = switching or SwitchingSettings()
        self.sigma_px = float(sigma_px)
        self.ess_threshold = float(ess_threshold)
        self.sigma_translation = float(sigma_translation)
        self.sigma_rotation = float(sigma_rotation)
        self.sigma_angle = float(sigma_angle)
        self.phase_rate = float(phase_rate)
        self.phase_rate_spread = float(phase_rate_spread)
        self.sigma_latent = float(sigma_latent)
        self.p_enter = float(p_enter)
        self.entry_phase = float(entry_phase)
        self.shift_iterations = int(shift_iterations)
        self.shift_cost = bool(shift_cost)
        self.shift_regularisation = float(shift_regularisation)
        self.model_floor = float(model_floor)
        self.init_spread = float(init_spread)
        self.ancestors: np.ndarray | None = None
        """Per particle of the latest cloud, the index of its parent in the previous cloud."""

    def settings(self) -> dict[str, object]:
        return {
            "name": self.name,
            "models": list(self.model_names[1:]),
            "n_particles": self.n_particles,
            "switching": self.switching.to_dict(),
            "sigma_px": self.sigma_px,
            "ess_threshold": self.ess_threshold,
            "sigma_translation": self.sigma_translation,
            "sigma_rotation": self.sigma_rotation,
            "sigma_angle": self.sigma_angle,
            "phase_rate": self.phase_rate,
            "phase_rate_spread": self.phase_rate_spread,
            "sigma_latent": self.sigma_latent,
            "p_enter": self.p_enter,
            "entry_phase": self.entry_phase,
            "shift_iterations": self.shift_iterations,
            "shift_cost": self.shift_cost,
            "shift_regularisation": self.shift_regularisation,
            "model_floor": self.model_floor,
            "init_spread": self.init_spread,
        }

    # ------------------------------------------------------------------ set-up

    def _build_tables(self) -> None:
        """Stack the models' mean and eigenposes as (K + 1, F, 20, 1 + q_max) tables [mean | eigenposes]."""
        models = list(self.models.values())
        self._q = max((m.n_components for m in models), default=0)
        F = max((m.n_frames for m in models), default=2)
        self._table = np.zeros((len(models) + 1, F, N_FINGER_ANGLES, 1 + self._q))
        self._n_frames = np.full(len(models) + 1, 2)
        self._q_of = np.zeros(len(models) + 1, dtype=int)
        for k, m in enumerate(models, start=1):
            self._table[k, : m.n_frames, :, 0] = m.mean
            self._table[k, : m.n_frames, :, 1 : 1 + m.n_components] = np.moveaxis(m.eigenposes, 0, -1)
            self._n_frames[k] = m.n_frames
            self._q_of[k] = m.n_components
        self._sigma2 = np.array([1.0] + [m.sigma2 for m in models])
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

    def _interpolated(self, mid: np.ndarray, mu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[mean | eigenposes] at phases mu (n, 20, 1 + q_max) and its derivative in mu (eq. 3.12, piecewise linear)."""
        nf = self._n_frames[mid]
        s = np.clip(mu, 0.0, 1.0) * (nf - 1)
        k = np.minimum(s.astype(np.int64), nf - 2)
        t = (s - k)[:, None, None]
        T0, T1 = self._table[mid, k], self._table[mid, k + 1]
        return T0 + t * (T1 - T0), (nf - 1)[:, None, None] * (T1 - T0)

    def _action_angles(self, mid: np.ndarray, mu: np.ndarray, a: np.ndarray) -> np.ndarray:
        """pose_k(mu, a) (n, 20) for action ids ``mid`` (n,), phases (n,), latents (n, q_max) (eq. 3.12)."""
        G, _ = self._interpolated(mid, mu)
        return G[:, :, 0] + np.einsum("ndq,nq->nd", G[:, :, 1:], a)

    def _project_latent(self, mid: np.ndarray, mu: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """PPCA posterior mean of a given angles at phase mu: (sigma2 I + B^T B)^-1 B^T (y - m) (eq. 3.6)."""
        G, _ = self._interpolated(mid, mu)
        B = G[:, :, 1:]
        M = np.einsum("ndq,ndp->nqp", B, B) + self._sigma2[mid, None, None] * np.eye(self._q)
        # Padded latent dimensions have B = 0: their identity rows keep M regular and a = 0.
        M += (np.arange(self._q) >= self._q_of[mid, None])[:, :, None] * np.eye(self._q)
        rhs = np.einsum("ndq,nd->nq", B, angles - G[:, :, 0])
        return np.linalg.solve(M, rhs[..., None])[..., 0]

    # ------------------------------------------------------------------ Tracker protocol

    def start(self, observation: Observation) -> Estimate:
        """Spread the particles around ``keypoint_fit.initial_pose`` of the first frame, all free."""
        self._build_tables()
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
        self._a = np.zeros((n, self._q))
        self._logw = np.full(n, -np.log(n))
        self._optimum: dict[int, tuple[np.ndarray, float, np.ndarray]] = {0: (x0.copy(), 0.0, np.zeros(self._q))}
        self.ancestors = None
        return self._weigh_and_report(observation, self._groups(), np.zeros(len(self.model_names)))

    def step(self, observation: Observation) -> Estimate:
        if not hasattr(self, "_x"):
            raise RuntimeError("call start() before step()")
        self.ancestors = self._parents
        entered = self._transitions()
        groups = self._groups()
        shift, pen = self._mean_shift(observation, groups)
        self._propagate(shift, entered)
        return self._weigh_and_report(observation, groups, pen)

    # ------------------------------------------------------------------ one step

    def _groups(self) -> list[np.ndarray]:
        return [np.flatnonzero(self._mid == m) for m in range(len(self.model_names))]

    def _transitions(self) -> np.ndarray:
        """Completed actions become free; free particles enter action k with probability ``p_enter``; returns the entrants."""
        was_free = self._mid == 0
        done = ~was_free & (self._mu >= 1.0)
        self._mid[done] = 0
        self._mu[done] = 0.0
        self._a[done] = 0.0
        K = len(self.model_names) - 1
        r = self.rng.random(self.n_particles)
        # A particle that just completed an action rests a frame before it may begin another.
        enter = np.flatnonzero(was_free & (r < K * self.p_enter)) if K else np.zeros(0, dtype=np.int64)
        if enter.size:
            k = np.minimum(1 + (r[enter] / self.p_enter).astype(np.int64), K)
            mu = self.entry_phase * self.rng.random(enter.size)
            self._mid[enter] = k
            self._mu[enter] = mu
            self._a[enter] = self._project_latent(k, mu, self._x[enter, 7:])
            self._x[enter, 7:] = self._action_angles(k, mu, self._a[enter])
        self._mu_prev = self._mu.copy()
        return enter

    def _propagate(self, shift: np.ndarray, entered: np.ndarray) -> None:
        """Dynamics plus each model's mean shift ``shift`` (K + 1, 26) in one move of every particle.

        Global pose and free angles: random walk; action: the phase advances by a positive
        log-normal step (not in the frame a particle enters), the latent takes an AR(1) step.
        """
        n = self.n_particles
        rng = self.rng
        mid = self._mid
        free = np.flatnonzero(mid == 0)
        act = np.flatnonzero(mid > 0)
        delta = np.empty((n, N_INCREMENT))
        delta[:, :_N_GLOBAL] = rng.standard_normal((n, _N_GLOBAL)) * self._sd_global
        delta[:, _N_GLOBAL:] = 0.0
        delta[free, _N_GLOBAL:] = self.sigma_angle * rng.standard_normal((free.size, N_FINGER_ANGLES))
        d = shift[mid]
        delta[:, :_N_GLOBAL] += d[:, :_N_GLOBAL]
        delta[free, _N_GLOBAL:] += d[free, _N_GLOBAL:]
        self._x = apply_increment(self._x, delta)
        self._x[free, 7:] = np.minimum(np.maximum(self._x[free, 7:], _ANGLE_LO), _ANGLE_HI)
        if act.size:
            e = rng.standard_normal((act.size, 1 + self._q))
            s = self.phase_rate_spread
            advance = self.phase_rate * np.exp(s * e[:, 0] - 0.5 * s * s)
            advance[np.isin(act, entered, assume_unique=True)] = 0.0
            da = d[act]
            # The phase never runs backwards: a negative shift stops at last frame's phase.
            self._mu[act] = np.clip(self._mu[act] + advance + da[:, 6], self._mu_prev[act], 1.0)
            rho = np.sqrt(1.0 - self.sigma_latent**2)
            self._a[act] = rho * self._a[act] + self.sigma_latent * e[:, 1:] + da[:, 7 : 7 + self._q]
            self._x[act, 7:] = self._action_angles(mid[act], self._mu[act], self._a[act])

    def _predicted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Each present model's predicted mean particle: ids (M,), poses (M, 27), mu (M,), a (M, q)."""
        wn, mass = self._per_model(self._logw)
        ids = np.flatnonzero(np.isfinite(mass))
        x, mu, a = self._model_means(wn, ids)
        act = ids > 0
        if act.any():
            mu[act] = np.minimum(mu[act] + self.phase_rate, 1.0)
            x[act, 7:] = self._action_angles(ids[act], mu[act], a[act])
        return ids, x, mu, a

    def _mean_shift(self, observation: Observation, groups: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Per model: the shift (K + 1, 26) of its particles and the log importance correction (K + 1,)."""
        shift = np.zeros((len(self.model_names), N_INCREMENT))
        pen = np.zeros(len(self.model_names))
        ids, x0, mu0, a0 = self._predicted()
        if self.shift_iterations == 0 or observation.n_visible == 0 or ids.size == 0:
            return shift, pen
        # Start from last frame's optimum where the model had one (already converged), else the mean.
        x, mu, a = x0.copy(), mu0.copy(), a0.copy()
        for j, m in enumerate(ids):
            if m in self._optimum:
                xo, muo, ao = self._optimum[m]
                if m and abs(muo + self.phase_rate - mu0[j]) > _RESTART_PHASE:
                    continue  # the cloud moved on (new entrants): its mean is the better start
                x[j], mu[j], a[j] = xo, (min(muo + self.phase_rate, 1.0) if m else muo), ao
        act = ids > 0
        if act.any():
            x[act, 7:] = self._action_angles(ids[act], mu[act], a[act])
        delta, x, mu, a = self._gauss_newton(observation, ids, x0, mu0, a0, x, mu, a)
        self._optimum = {int(m): (x[j], mu[j], a[j]) for j, m in enumerate(ids)}
        shift[ids] = delta
        if self.shift_cost:
            pen[ids] = -0.5 * np.sum(self._P[ids] * delta * delta, axis=1)
        return shift, pen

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
                      a0: np.ndarray, x: np.ndarray, mu: np.ndarray, a: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Damped Gauss-Newton on  sum_j c_j log(1 + e_j) + lambda delta^T P delta / 2 + |a|^2 / 2  per model.

        delta is the increment from the predicted mean (x0, mu0, a0), lambda
        ``shift_regularisation``. Coordinates (26, padded): [dt, rotation vector, 20 angle
        steps] for free motion, [dt, rotation vector, d mu, d a, 0...] for an action.
        Starts at (x, mu, a); returns the best iterate (the start counts, so the cost never
        rises): its increment from the prediction (M, 26), pose (M, 27), mu (M,) and a (M, q).
        """
        z, conf = observation.keypoints, observation.confidence
        s2 = self.sigma_px * self.sigma_px
        M = ids.size
        P = self._P[ids] * self.shift_regularisation
        lat, keep = self._lat[ids], self._keep[ids]
        diag_extra = P + lat + (1.0 - keep)
        act = np.flatnonzero(ids > 0)
        angle_keep = np.zeros((M, N_INCREMENT))
        angle_keep[ids == 0] = 1.0
        angle_keep[:, :_N_GLOBAL] = 1.0
        q = self._q
        delta = self._offset(ids, x0, mu0, a0, x, mu, a)
        iterates = []
        for it in range(self.shift_iterations + 1):
            last = it == self.shift_iterations
            if last:
                uv = project_keypoints(x, self.camera, self.shape)
            else:
                uv, J = projected_jacobian_local(x, self.camera, self.shape)
            d = uv - z
            e = np.sum(d * d, axis=2) / s2
            a_full = np.zeros((M, N_INCREMENT))
            a_full[:, 7 : 7 + q] = a
            a_full *= lat
            cost = np.log1p(e) @ conf + 0.5 * np.sum(P * delta * delta + a_full * a_full, axis=1)
            iterates.append((cost, x, mu, a))
            if last:
                break
            J = J.reshape(M, 2 * N_KEYPOINTS, N_INCREMENT)
            if act.size:
                G, dG = self._interpolated(ids[act], mu[act])
                dmu = dG[:, :, 0] + (dG[:, :, 1:] @ a[act, :, None])[..., 0]
                Ja = J[act, :, _N_GLOBAL:]
                Jc = np.zeros((act.size, 2 * N_KEYPOINTS, N_FINGER_ANGLES))
                Jc[:, :, 0] = (Ja @ dmu[..., None])[..., 0]
                Jc[:, :, 1 : 1 + q] = Ja @ G[:, :, 1:]
                J[act, :, _N_GLOBAL:] = Jc
            # IRLS weights of the Cauchy cost: d^2/dr^2 of c log(1 + r^2/s^2) ~ 2 c / (s^2 (1 + e)).
            w = np.repeat(2.0 * conf / (s2 * (1.0 + e)), 2, axis=1)
            JwT = (J * w[:, :, None]).transpose(0, 2, 1)
            H = JwT @ J
            g = (JwT @ d.reshape(M, 2 * N_KEYPOINTS, 1))[..., 0] + P * delta + a_full
            H[:, _DIAG, _DIAG] *= 1.0 + _GN_DAMPING
            H[:, _DIAG, _DIAG] += diag_extra
            step = -np.linalg.solve(H, g[..., None])[..., 0] * keep
            delta = delta + step
            x = apply_increment(x, step * angle_keep)
            x[:, 7:] = np.minimum(np.maximum(x[:, 7:], _ANGLE_LO), _ANGLE_HI)
            if act.size:
                mu = mu.copy()
                a = a.copy()
                mu[act] = np.clip(mu[act] + step[act, 6], 0.0, 1.0)
                a[act] += step[act, 7 : 7 + q]
                x[act, 7:] = self._action_angles(ids[act], mu[act], a[act])
        costs = np.array([c for c, *_ in iterates])
        pick = np.argmin(costs, axis=0)
        x = np.array([iterates[i][1][j] for j, i in enumerate(pick)])
        mu = np.array([iterates[i][2][j] for j, i in enumerate(pick)])
        a = np.array([iterates[i][3][j] for j, i in enumerate(pick)]).reshape(M, q)
        # Clipping (limits, mu in [0, 1]) makes the summed steps drift from the pose reached.
        return self._offset(ids, x0, mu0, a0, x, mu, a), x, mu, a

    def _per_model(self, logw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights normalised within each particle's model (N,) and each model's log mass (K + 1,), -inf if empty."""
        K1 = len(self.model_names)
        mx = np.full(K1, -np.inf)
        np.maximum.at(mx, self._mid, logw)
        e = np.exp(logw - mx[self._mid])
        s = np.bincount(self._mid, weights=e, minlength=K1)
        with np.errstate(divide="ignore"):
            logmass = mx + np.log(s)
        return e / s[self._mid], logmass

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

    def _weigh_and_report(self, observation: Observation, groups: list[np.ndarray], pen: np.ndarray) -> Estimate:
        ll = log_likelihood(project_keypoints(self._x, self.camera, self.shape), observation, self.sigma_px)
        pred = self._logw
        lw = pred + ll + pen[self._mid]
        _, pred_mass = self._per_model(pred)
        wn, mass = self._per_model(lw)
        present = np.isfinite(mass)
        ev = np.where(present, mass - np.where(present, pred_mass, 0.0), -np.inf)
        evidence = dict(zip(self.model_names, ev.tolist()))
        total = _logsumexp(mass[present])
        self._logw = lw - total
        w = np.exp(self._logw)
        w /= w.sum()
        ess = effective_sample_size(w)
        current = self.model_names.index(self._criterion.model)
        phase = float(wn[groups[current]] @ self._mu[groups[current]]) if current and groups[current].size else None
        decision = self._criterion.update(evidence, phase=phase)
        chosen = self.model_names.index(decision.model)
        if not present[chosen]:
            # The decided model has lost its particles: report the heaviest model instead.
            chosen = int(np.argmax(mass))
        pose, mu, a = (v[0] for v in self._model_means(wn, np.array([chosen])))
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
        )
        if resample:
            self._resample(wn, mass, groups)
        else:
            self._parents = np.arange(self.n_particles)
        return estimate

    def _resample(self, wn: np.ndarray, logmass: np.ndarray, groups: list[np.ndarray]) -> None:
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
        counts = _allocate(mass / mass.sum(), n - floor * present.size) + floor
        parents = np.empty(n, dtype=np.int64)
        logw = np.empty(n)
        start = 0
        for m, c in zip(present, counts):
            idx = groups[m]
            parents[start : start + c] = idx[systematic_resample(wn[idx], u, c)]
            logw[start : start + c] = logmass[m] - np.log(c)
            start += c
        self._logw = logw - _logsumexp(logw)
        self._x = self._x[parents]
        self._mid = self._mid[parents]
        self._mu = self._mu[parents]
        self._a = self._a[parents]
        self._parents = parents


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
