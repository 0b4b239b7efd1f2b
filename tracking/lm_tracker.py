"""Levenberg-Marquardt hand trackers: ``lm`` (free model and action priors) and ``lm-free``.

Every frame both fit the *free* model, the global pose and 20 finger angles, to the
visible 2D keypoints, starting from the previous solution (Panteleris et al., "Using a
single RGB frame for real time 3D hand pose estimation in the wild", WACV 2018):

    E_free(x) = 1/2 sum_j w_j |u_j(x) - z_j|^2 / s^2 + 1/2 |x / sigma_step|^2,   w_j = c_j^3

``x`` is the local increment (translation, rotation vector, angle steps) from the previous
solution, ``c_j`` the confidence (cubed: unreliable detections count little) and ``s`` the
pixel scale. ``lm-free`` is this fit alone, solved by ``scipy.optimize.least_squares``
(MINPACK Levenberg-Marquardt; the weights already discount unreliable detections, so no
robust loss; joint limits by clipping the solution).

``lm`` explains the same frame with each action model k in addition (``MotionModel``:
angles = pose_k(mu, a) + e, eq. 3.12), in closed form. The keypoint residuals are
expanded to first order at the free optimum x*, ``r(x* + d) ~ r* + J d`` (the Gauss-Newton
model of the same data term), so that the data term is a quadratic in the pose change d
and every action's frame likelihood is a Gaussian integral:

    Z_k(mu) = int exp(-1/2 |r* + J d|^2) N(d_g; -x*_g, S_g) N(a; a_bar, (I + Lambda)^-1)
              N(e; c, sigma_deviation^2 I)  with angles theta* + d_theta = pose_k(mu, a) + e

The global change d_g, the deviation e and the latent a are integrated out in turn
(``_Frame``, ``_action_terms``): what is left for each phase is a q x q problem, evaluated for all
phases of a grid at once. The terms:

- d_g ~ N(-x*_g, S_g): the global pose moves little from the previous frame (the free
  fit's temporal term, the same for every model);
- a: the PPCA prior N(0, I) plus the information (eta, Lambda) of the recent frames of
  this execution, ``Lambda <- lambda (Lambda + H_a)``, ``eta <- lambda (eta + h_a)`` (the
  frame's information on a, deviation integrated out; forgetting ``lambda`` a frame), so
  the latent adapts online to the recent visible frames;
- e ~ N(c, sigma_deviation^2): the angles' deviation from the model, centred at
  ``c = rho D / (1 + h sigma_deviation^2)``, the joint's last deviation D decaying by
  ``rho`` a frame, where the keypoints say little about the angle (h: its data
  information) and 0 where they pin it: a hidden joint follows the model and keeps its
  last observed deviation, a visible one is judged against the model itself.

Phase: each action keeps a distribution over a grid of phases (a forward filter). Per
frame the phase advances by a Gaussian step (mean ``phase_rate``, sd ``sigma_phase``;
mass that would pass 1 stays at 1); an execution may also begin (mu = 0) with the
probability the switching chain gives to entering k from free,
``p_free p_enter / K`` against ``p_k (1 - p_abort)`` (the criterion's posterior of the
previous frame), so the action's phase and its evidence are those of the joint
(model, phase) chain. The evidence handed to ``SwitchingCriterion`` is the predictive
likelihood over the phases, tempered as the criterion tempers it (beta, its temperature):

    log_evidence_k = 1/beta log sum_mu p(mu | past) Z_k(mu)^beta

The free model's evidence is the Laplace approximation of the same integral with its own
prior, ``-E(x*) - 1/2 log det(J^T J + P0) + 1/2 log det P0`` (P0 the temporal term's
precision): it charges the free model's 20 angles for their freedom (Occam factor), so
no hand-set dimension penalty is needed. Each action's pose is its posterior mean, over
the phase posterior; its reported phase the posterior mean phase (never decreasing while
the action is decided). An action that completes (phase >= completion_phase) or ends
starts afresh.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from tracking.camera import Camera
from tracking.hand_model import (
    N_FINGER_ANGLES,
    N_INCREMENT,
    HandShape,
    apply_increment,
    clip_to_limits,
    forward_kinematics,
    project_keypoints,
    projected_jacobian_local,
)
from tracking.keypoint_fit import initial_pose
from tracking.motion_model import MotionModel
from tracking.switching import SwitchingCriterion, SwitchingSettings
from tracking.tracker import MODEL_FREE, Decision, Estimate, ModelFit, Observation

_N_GLOBAL = 6

DEFAULT_SWITCHING = SwitchingSettings()
"""Switching settings of ``lm`` when none are given."""


@dataclass
class _ActionState:
    """Per-action state carried between frames: phase posterior on the grid, the latent's
    information (eta, Lambda) from recent frames, last deviation, reported phase."""

    phase_probs: np.ndarray
    info: np.ndarray
    eta: np.ndarray
    deviation: np.ndarray
    phase: float = 0.0

    @classmethod
    def fresh(cls, n_phases: int, q: int, deviation: np.ndarray | None = None) -> _ActionState:
        probs = np.zeros(n_phases)
        probs[0] = 1.0
        dev = np.zeros(N_FINGER_ANGLES) if deviation is None else deviation
        return cls(phase_probs=probs, info=np.zeros((q, q)), eta=np.zeros(q), deviation=dev)


@dataclass(frozen=True)
class _Fit:
    """The free fit's optimum: pose (27,) within the limits and as solved, the increment x,
    residuals and Jacobian (rows, vars) at the solution (data rows first), and the keypoint
    rows' Jacobian w.r.t. the local increment at the solution (only with action models)."""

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
class _Frame:
    """The frame's data term as a Gaussian in the angle change d (from the free optimum),
    the global change already integrated out, and the deviation e ~ N(0, s2 I) too:

        int exp(-1/2 |r* + J d|^2) N(d_g; -x*_g, S_g) dd_g = exp(-1/2 d^T H d - g^T d - c) Z_g
        int exp(-1/2 (w + e)^T H (w + e) - g^T (w + e)) N(e; 0, s2) de
            = exp(-1/2 w^T G w - gt^T w) Z_e,   G = (I + s2 H)^-1 H,  gt = (I + s2 H)^-1 g

    ``log_const`` = -c + log Z_g + log Z_e; ``global_of`` maps an angle change to the
    global change's posterior mean (``Kg d + kg``)."""

    H: np.ndarray
    g: np.ndarray
    G: np.ndarray
    gt: np.ndarray
    Minv: np.ndarray
    log_const: float
    Kg: np.ndarray
    kg: np.ndarray


class LMTracker:
    """Levenberg-Marquardt tracker; ``lm`` with action models, ``lm-free`` without (module docstring)."""

    def __init__(
        self,
        camera: Camera,
        shape: HandShape,
        models: Mapping[str, MotionModel] | None = None,
        *,
        name: str | None = None,
        switching: SwitchingSettings | None = None,
        sigma_px: float = 2.0,
        confidence_power: float = 3.0,
        sigma_translation: float = 0.03,
        sigma_rotation: float = 0.2,
        sigma_angle: float = 0.3,
        phase_rate: float = 1.0 / 27.0,
        sigma_phase: float = 0.012,
        phase_grid: int = 60,
        latent_forgetting: float = 0.9,
        deviation_decay: float = 0.9,
        sigma_deviation: float = 0.05,
        free_log_evidence_offset: float = 0.0,
        max_nfev_free: int = 8,
        tolerance: float = 1e-6,
    ) -> None:
        self.camera = camera
        self.shape = shape
        self.models = dict(models or {})
        self.name = name if name is not None else ("lm" if self.models else "lm-free")
        self.model_names = (MODEL_FREE, *self.models)
        self.switching = switching or DEFAULT_SWITCHING
        self.sigma_px = sigma_px
        self.confidence_power = confidence_power
        self.sigma_translation = sigma_translation
        self.sigma_rotation = sigma_rotation
        self.sigma_angle = sigma_angle
        self.phase_rate = phase_rate
        self.sigma_phase = sigma_phase
        self.phase_grid = phase_grid
        self.latent_forgetting = latent_forgetting
        self.deviation_decay = deviation_decay
        self.sigma_deviation = sigma_deviation
        self.free_log_evidence_offset = free_log_evidence_offset
        self.max_nfev_free = max_nfev_free
        self.tolerance = tolerance
        self._validate()

    def _validate(self) -> None:
        if MODEL_FREE in self.models:
            raise ValueError(f"an action model may not be called {MODEL_FREE!r}")
        positive = ("sigma_px", "sigma_translation", "sigma_rotation", "sigma_angle", "sigma_phase",
                    "sigma_deviation", "tolerance")
        for key in positive:
            value = getattr(self, key)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be positive and finite, got {value}")
        if not (np.isfinite(self.confidence_power) and self.confidence_power >= 0):
            raise ValueError(f"confidence_power must be >= 0, got {self.confidence_power}")
        for key in ("latent_forgetting", "deviation_decay"):
            value = getattr(self, key)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{key} must be in [0, 1], got {value}")
        if not 0.0 <= self.phase_rate < 1.0:
            raise ValueError(f"phase_rate must be in [0, 1), got {self.phase_rate}")
        if int(self.phase_grid) < 2:
            raise ValueError(f"phase_grid must be at least 2 intervals, got {self.phase_grid}")
        if not np.isfinite(self.free_log_evidence_offset):
            raise ValueError("free_log_evidence_offset must be finite")
        if int(self.max_nfev_free) < 1:
            raise ValueError(f"max_nfev_free must be at least 1, got {self.max_nfev_free}")
        for key, model in self.models.items():
            if model.dim != N_FINGER_ANGLES:
                raise ValueError(f"model {key!r} models {model.dim} angles, expected {N_FINGER_ANGLES}")

    def settings(self) -> dict[str, object]:
        """Every setting that changes the output (JSON-serialisable)."""
        keys = ("sigma_px", "confidence_power", "sigma_translation", "sigma_rotation", "sigma_angle", "phase_rate",
                "sigma_phase", "latent_forgetting", "deviation_decay", "sigma_deviation",
                "free_log_evidence_offset", "tolerance")
        out: dict[str, object] = {"name": self.name, "models": list(self.models)}
        out.update({key: float(getattr(self, key)) for key in keys})
        out["phase_grid"] = int(self.phase_grid)
        out["max_nfev_free"] = int(self.max_nfev_free)
        out["switching"] = self.switching.to_dict()
        return out

    # -- tracking ---------------------------------------------------------------------------

    def start(self, observation: Observation) -> Estimate:
        """Initialise from the first frame (``keypoint_fit.initial_pose``), then track it."""
        pose, _ = initial_pose(observation, self.camera, self.shape)
        self._pose = pose
        self._criterion = SwitchingCriterion(self.model_names, self.switching)
        if self.models:
            self._grid = np.linspace(0.0, 1.0, int(self.phase_grid) + 1)
            self._mean, self._basis = _phase_tables(self.models.values(), self._grid)
            self._advance = _advance_matrix(self._grid, self.phase_rate, self.sigma_phase)
            q = self._basis.shape[-1]
            self._states = {k: _ActionState.fresh(len(self._grid), q) for k in self.models}
        return self._track(observation)

    def step(self, observation: Observation) -> Estimate:
        """Track the next frame from the previous solution."""
        if not hasattr(self, "_pose"):
            raise RuntimeError("call start() before step()")
        return self._track(observation)

    def _track(self, obs: Observation) -> Estimate:
        free = self._fit_free(obs)
        fits = {MODEL_FREE: ModelFit(pose=free.pose, cost=free.cost, data_cost=free.data_cost, iterations=free.nfev)}
        evidence = {MODEL_FREE: self._log_evidence(free, self._free_prior_logdet()) + self.free_log_evidence_offset}
        current = self._criterion.model
        if self.models:
            action_fits, action_evidence = self._fit_actions(free, current)
            fits.update(action_fits)
            evidence.update(action_evidence)
        phase = fits[current].phase if current != MODEL_FREE else None
        decision = self._criterion.update(evidence, phase=phase)
        self._after_decision(decision, current)
        chosen = fits[decision.model]
        self._pose = chosen.pose
        joints = forward_kinematics(chosen.pose, self.shape)
        return Estimate(
            pose=chosen.pose.copy(),
            joints=joints,
            keypoints=self.camera.project(joints),
            model=decision.model,
            phase=chosen.phase,
            latent=chosen.latent.copy(),
            decision=decision,
            fits=fits,
        )

    def _after_decision(self, decision: Decision, previous: str) -> None:
        """Executions that ended (completed or aborted) and candidate actions (not decided) whose
        phase completed start afresh: an action is entered at its beginning."""
        for key, state in self._states.items() if self.models else ():
            if key == decision.model:
                continue
            if previous == key or state.phase >= self.switching.completion_phase:
                self._states[key] = _ActionState.fresh(len(self._grid), self._basis.shape[-1], state.deviation)

    # -- the free fit ------------------------------------------------------------------------

    def _weights(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Visible keypoint indices, their observed pixels and row scales sqrt(c^p) / s (per coordinate)."""
        vis = np.flatnonzero(obs.visible)
        scale = np.sqrt(obs.confidence[vis] ** self.confidence_power) / self.sigma_px
        return vis, obs.keypoints[vis], np.repeat(scale, 2)

    def _global_sigmas(self) -> np.ndarray:
        return np.array([self.sigma_translation] * 3 + [self.sigma_rotation] * 3)

    def _free_sigmas(self) -> np.ndarray:
        return np.concatenate([self._global_sigmas(), np.full(N_FINGER_ANGLES, self.sigma_angle)])

    def _free_prior_logdet(self) -> float:
        return float(-2.0 * np.sum(np.log(self._free_sigmas())))

    def _solve(self, residuals, jacobian, x0: np.ndarray, max_nfev: int, x_scale: np.ndarray):
        tol = self.tolerance
        return least_squares(residuals, x0, jac=jacobian, method="lm", max_nfev=max_nfev, x_scale=x_scale,
                             ftol=tol, xtol=tol, gtol=tol)

    def _fit_free(self, obs: Observation) -> _Fit:
        anchor = self._pose
        vis, z, scale = self._weights(obs)
        inv_sigma = 1.0 / self._free_sigmas()
        cache = _KeypointCache(self.camera, self.shape, vis)

        def pose_of(x: np.ndarray) -> np.ndarray:
            return apply_increment(anchor, x)

        def residuals(x: np.ndarray) -> np.ndarray:
            uv = cache.pixels(pose_of(x))
            return np.concatenate([scale * (uv - z).ravel(), inv_sigma * x])

        def jacobian(x: np.ndarray) -> np.ndarray:
            Jk = cache.jacobian(pose_of(x))
            Jk[:, 3:6] = Jk[:, 3:6] @ _left_jacobian(x[3:6])
            return np.vstack([scale[:, None] * Jk, np.diag(inv_sigma)])

        res = self._solve(residuals, jacobian, np.zeros(N_INCREMENT), self.max_nfev_free, 1.0 / inv_sigma)
        solved = pose_of(res.x)
        local = scale[:, None] * cache.jacobian(solved) if self.models else None
        r = res.fun
        n_data = 2 * len(vis)
        return _Fit(pose=clip_to_limits(solved), pose_unclipped=solved, x=res.x, cost=0.5 * float(r @ r),
                    data_cost=0.5 * float(r[:n_data] @ r[:n_data]), fun=r, jac=res.jac, n_data=n_data,
                    nfev=int(res.nfev), local_jac=local)

    def _log_evidence(self, fit: _Fit, prior_logdet: float) -> float:
        """Laplace: -E(x*) - 1/2 log det(J^T J) + 1/2 log det P0."""
        _, logdet = np.linalg.slogdet(fit.jac.T @ fit.jac)
        return float(-fit.cost - 0.5 * logdet + 0.5 * prior_logdet)

    # -- the action models -------------------------------------------------------------------

    def _frame(self, free: _Fit) -> _Frame:
        """Integrate the global change and the deviation out of the frame's data term (``_Frame``)."""
        J = free.local_jac
        r = free.fun[: free.n_data]
        H = J.T @ J
        g = J.T @ r
        Pg = 1.0 / self._global_sigmas() ** 2
        bg = g[:_N_GLOBAL] + Pg * free.x[:_N_GLOBAL]  # the prior's mean is -x*_g
        Ag = H[:_N_GLOBAL, :_N_GLOBAL] + np.diag(Pg)
        sol = np.linalg.solve(Ag, np.column_stack([H[:_N_GLOBAL, _N_GLOBAL:], bg]))
        Kg, kg = -sol[:, :-1], -sol[:, -1]
        Ht = H[_N_GLOBAL:, _N_GLOBAL:] + H[_N_GLOBAL:, :_N_GLOBAL] @ Kg
        gt = g[_N_GLOBAL:] + H[_N_GLOBAL:, :_N_GLOBAL] @ kg
        c = 0.5 * float(r @ r) + 0.5 * float(Pg @ free.x[:_N_GLOBAL] ** 2) + 0.5 * float(bg @ kg)
        log_zg = 0.5 * (float(np.sum(np.log(Pg))) - np.linalg.slogdet(Ag)[1])
        s2 = self.sigma_deviation**2
        M = np.eye(N_FINGER_ANGLES) + s2 * Ht
        Minv = np.linalg.inv(M)
        G = Minv @ Ht
        G = 0.5 * (G + G.T)
        g_dev = Minv @ gt
        log_ze = 0.5 * s2 * float(gt @ g_dev) - 0.5 * np.linalg.slogdet(M)[1]
        return _Frame(H=Ht, g=gt, G=G, gt=g_dev, Minv=Minv, log_const=-c + log_zg + log_ze, Kg=Kg, kg=kg)

    def _fit_actions(self, free: _Fit, current: str) -> tuple[dict[str, ModelFit], dict[str, float]]:
        """Every action's evidence, phase posterior, latent and pose for this frame, at once."""
        frame = self._frame(free)
        names = list(self.models)
        states = [self._states[k] for k in names]
        theta0 = free.pose_unclipped[7:]
        s = self.switching
        beta = s.temperature
        post = self._criterion.posterior
        enter = post[MODEL_FREE] * s.p_enter / len(names)
        h = np.einsum("ri,ri->i", free.local_jac[:, _N_GLOBAL:], free.local_jac[:, _N_GLOBAL:])
        centre = np.array([self.deviation_decay * st.deviation for st in states]) / (
            1.0 + h * self.sigma_deviation**2)  # (K, 20)
        # Prediction: advance the phase; an execution may begin (weight from the switching chain).
        stay = np.array([post[k] * (1.0 - s.p_abort) for k in names])
        w0 = enter / (stay + enter)
        probs = (1.0 - w0)[:, None] * (np.array([st.phase_probs for st in states]) @ self._advance)
        probs[:, 0] += w0
        info = (1.0 - w0)[:, None, None] * np.array([st.info for st in states])
        eta = (1.0 - w0)[:, None] * np.array([st.eta for st in states])
        logz, a_post, w_post, H_a, h_a = _action_terms(frame, self._mean, self._basis, centre - theta0, info, eta)
        # Tempered phase posterior and predictive evidence.
        ell = beta * (logz + frame.log_const)
        with np.errstate(divide="ignore"):
            lp = np.log(probs) + ell
        top = lp.max(axis=1, keepdims=True)
        weights = np.exp(lp - top)
        total = weights.sum(axis=1)
        evidence_arr = (top[:, 0] + np.log(total)) / beta
        phi = weights / total[:, None]
        fits: dict[str, ModelFit] = {}
        evidence: dict[str, float] = {}
        lam = self.latent_forgetting
        for i, key in enumerate(names):
            st = states[i]
            w_bar = phi[i] @ w_post[i]
            d = w_bar - self.sigma_deviation**2 * (frame.Minv @ (frame.H @ w_bar + frame.g))
            pose = apply_increment(free.pose_unclipped, np.concatenate([frame.Kg @ d + frame.kg,
                                                                         np.zeros(N_FINGER_ANGLES)]))
            pose[7:] = theta0 + d
            pose = clip_to_limits(pose)
            latent = phi[i] @ a_post[i]
            mean_phase = float(phi[i] @ self._grid)
            phase = max(st.phase, mean_phase) if key == current else mean_phase
            st.phase_probs = phi[i]
            st.info = lam * (info[i] + np.einsum("g,gij->ij", phi[i], H_a[i]))
            st.eta = lam * (eta[i] + phi[i] @ h_a[i])
            st.deviation = d - w_bar + centre[i]
            st.phase = phase
            dx = np.concatenate([frame.Kg @ d + frame.kg, d])
            rd = free.fun[: free.n_data] + free.local_jac @ dx
            evidence[key] = float(evidence_arr[i])
            fits[key] = ModelFit(pose=pose, cost=-evidence[key], data_cost=0.5 * float(rd @ rd), phase=phase,
                                 latent=latent[: self.models[key].n_components].copy(), iterations=1)
        return fits, evidence


def _action_terms(frame: _Frame, mean: np.ndarray, basis: np.ndarray, offset: np.ndarray, info: np.ndarray,
                  eta: np.ndarray) -> tuple[np.ndarray, ...]:
    """The latent integral of every action k at every grid phase p.

    With w(a) = mean + basis a + offset - theta* (the model's angle change, deviation centre
    included), the frame says ``exp(-f(a))``, f(a) = 1/2 w^T G w + gt^T w (``_Frame``), i.e.
    information H_a = B^T G B and h_a = -B^T (G w(0) + gt) on a; with the prior
    N(a_bar, P^-1), P = I + Lambda, a_bar = P^-1 eta:

        log int exp(-f(a)) N(a; a_bar, P^-1) da = -f(a_bar) + 1/2 r^T S^-1 r - 1/2 log det S + 1/2 log det P,
        S = P + H_a,  r = H_a a_bar - h_a (the gradient at a_bar),  a* = a_bar - S^-1 r.

    Shapes: mean (K, P, D), basis (K, P, D, q), offset (K, D), info (K, q, q), eta (K, q).
    Returns log Z (K, P), a* (K, P, q), w(a*) (K, P, D), H_a (K, P, q, q), h_a (K, P, q).
    """
    q = basis.shape[-1]
    w0 = mean + offset[:, None, :]
    Bt = np.swapaxes(basis, -1, -2)
    H_a = Bt @ (frame.G @ basis)
    Gw = w0 @ frame.G
    h_a = -(Bt @ (Gw + frame.gt)[..., None])[..., 0]
    P = np.eye(q) + info
    a_bar = np.linalg.solve(P, eta[..., None])[..., 0]
    Ha_bar = (H_a @ a_bar[:, None, :, None])[..., 0]
    f_bar = 0.5 * np.sum(w0 * Gw, axis=-1) + w0 @ frame.gt + np.sum((0.5 * Ha_bar - h_a) * a_bar[:, None], axis=-1)
    r = Ha_bar - h_a
    S = P[:, None] + H_a
    step = np.linalg.solve(S, r[..., None])[..., 0]
    logdet_S = 2.0 * np.sum(np.log(np.diagonal(np.linalg.cholesky(S), axis1=-2, axis2=-1)), axis=-1)
    logz = -f_bar + 0.5 * np.sum(r * step, axis=-1) - 0.5 * logdet_S + 0.5 * np.linalg.slogdet(P)[1][:, None]
    a_post = a_bar[:, None] - step
    w_post = w0 + (basis @ a_post[..., None])[..., 0]
    return logz, a_post, w_post, H_a, h_a


def _phase_tables(models, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean poses (K, P, D) and eigenposes (K, P, D, q_max) of the models at the grid phases
    (``MotionModel.basis``); models with fewer latent dimensions get zero eigenposes, which
    change no pose and no evidence."""
    tables = [m.basis(grid) for m in models]
    q = max(B.shape[-1] for _, B in tables)
    mean = np.stack([m for m, _ in tables])
    basis = np.zeros((*mean.shape, q))
    for i, (_, B) in enumerate(tables):
        basis[i, ..., : B.shape[-1]] = B
    return mean, basis


def _advance_matrix(grid: np.ndarray, rate: float, sigma: float) -> np.ndarray:
    """T[i, j] = p(phase j | phase i) of one frame: a step ~ N(rate, sigma^2) rounded to the
    grid, never backwards; mass that would pass the last phase stays there."""
    n = len(grid)
    dx = grid[1] - grid[0]
    steps = np.arange(int(np.ceil((rate + 4.0 * sigma) / dx)) + 1)
    w = np.exp(-0.5 * ((steps * dx - rate) / sigma) ** 2)
    w /= w.sum()
    T = np.zeros((n, n))
    rows = np.arange(n)
    for k, wk in zip(steps, w):
        np.add.at(T, (rows, np.minimum(rows + k, n - 1)), wk)
    return T


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(phi + h) = exp(J_l(phi) h) exp(phi) to first order."""
    theta2 = float(phi @ phi)
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta2 < 1e-12:
        return np.eye(3) + 0.5 * K
    theta = np.sqrt(theta2)
    return np.eye(3) + ((1.0 - np.cos(theta)) / theta2) * K + ((theta - np.sin(theta)) / (theta2 * theta)) * (K @ K)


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
        uv = project_keypoints(pose, self.camera, self.shape)[self.visible]
        self._uv = [*self._uv[-1:], (key, uv)]
        return uv

    def jacobian(self, pose: np.ndarray) -> np.ndarray:
        """(2 n_visible, 26) d pixels / d local increment of the visible keypoints (a fresh array)."""
        key = pose.tobytes()
        for k, _, J in self._jac:
            if k == key:
                return J.copy()
        uv, J = projected_jacobian_local(pose[None], self.camera, self.shape)
        J = J[0][self.visible].reshape(-1, N_INCREMENT)
        self._jac = [*self._jac[-1:], (key, uv[0][self.visible], J)]
        return J.copy()


__all__ = ["LMTracker"]
