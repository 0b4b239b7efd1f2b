"""A learnt Gauss-Markov prior on the hand pose and its Kalman filter (pure numerics).

Angles. The prior on the 20 finger angles x_t (learnt by ``replay.priors`` from every
training frame) is a stationary first-order Gauss-Markov process with marginal N(m, C) and
covariance Q of the frame-to-frame change x_t - x_{t-1}:

    x_t - m = A (x_{t-1} - m) + w_t,    w_t ~ N(0, S),
    A = I - Q C^-1 / 2,                 S = Q - Q C^-1 Q / 4.

With this A and S, Cov(x_{t-1}) = C gives Cov(x_t) = A C A^T + S = C (A C A^T = C - Q +
Q C^-1 Q / 4) and Cov(x_t - x_{t-1}) = (A - I) C (A - I)^T + S = Q: both learnt
covariances hold exactly, so a hidden angle's predictive spread is the training data's
and nothing is inflated by hand. S is positive semi-definite while C >= Q / 4 (changes
smaller than the spread), which training data satisfy; any negative eigenvalue of S is
clipped to 0. C is a PPCA covariance W W^T + sigma2 I (Tipping & Bishop 1999) pooled over
all training frames, Q the full covariance of their changes: the correlations between
fingers, in C and in Q, carry what the visible fingers say about a hidden one.

A regime may change from frame to frame: while the tracker weighs action k at phase mu,
the marginal becomes the action's N(m_k(mu), C_k) (``Regime``; a mixture over the models
by the switching posterior is moment-matched, ``mixture``), and the recursion runs about
the moving mean, so a hidden finger follows the action's mean motion:

    x_t - m_t = A_t (x_{t-1} - m_{t-1}) + w_t,   A_t = I - Q C_t^-1 / 2,   S_t = Q - Q C_t^-1 Q / 4.

Global pose (``motion``): ``"fit"`` takes the keypoint fit's global pose as it is (the
angles' data term is then the fit's, conditioned on it); ``"random-walk"`` filters it
jointly with the angles, with the learnt covariance G1 of its frame-to-frame change;
``"constant-velocity"`` adds a velocity v (6) with the learnt covariance G2 of its change
(the second difference of the pose). The global pose lives on R^3 x SO(3): the state is an
error (increment) about a nominal pose, in the coordinates of
``hand_model.apply_increment`` (translation, rotation vector in the camera frame, angle
steps), and x (+) d means ``apply_increment(x, d)``, y (-) x its inverse (``pose_difference``).

The filter (``PoseFilter``), per frame, with p, P the previous posterior (nominal pose and
error covariance) and F_t the transition's Jacobian (identity on the global pose, A_t on
the angles, the velocity added to the pose under constant velocity):

    predict:  p- = p (+) [v, m_t + A_t (theta - m_{t-1}) - theta],   P- = F_t P F_t^T + W_t
    update:   d = (P-^-1 + H)^-1 b,   p = p- (+) d,   P = (P-^-1 + H)^-1

W_t holds G1 (random walk) or G2 (on the velocity) and S_t. The data term is the keypoint
fit's Gauss-Newton quadratic about its optimum x*: 1/2 |r* + J (x (-) x*)|^2 / s^2, with J
the keypoint rows' Jacobian at x* (local increment), r* the weighted residuals and s^2 the
variance factor (``VarianceFactor``): the fit's pixel scale and confidence weights are a
robust tracker's choices, not calibrated noise, and s^2 = sum |r*|^2 / sum (n - p_eff)
(n residuals, p_eff the fit's effective number of parameters) over the frames so far rescales
them to the residuals actually seen. About p-, with e = x* (-) p-, this is information
H = J^T J / s^2 and information vector b = (H e - J^T r* / s^2). Where the keypoints pin
a coordinate (large H) the data wins; an angle of a hidden finger (zero rows and columns in
H) takes its prediction, moved through P's correlations by what the visible fingers show.
The update never inverts P-: with M = I + P- H, d = M^-1 P- b and P = M^-1 P-.
Angles are clipped to the joint limits after each update.

Every step returns what a Rauch-Tung-Striebel backward pass needs (``FilterStep``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handreplay.tracking.hand_model import N_FINGER_ANGLES, N_INCREMENT, POSE_LOWER, POSE_UPPER, apply_increment
from handreplay.tracking.rotations import quat_multiply, quat_to_rotvec

N_GLOBAL = 6
MOTIONS = ("fit", "random-walk", "constant-velocity")
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
START_GLOBAL_SD = np.array([1.0, 1.0, 1.0, np.pi, np.pi, np.pi])
"""Standard deviations (m, rad) of the global pose before the first frame: uninformative next to the keypoints."""


def _sym(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _psd(M: np.ndarray) -> np.ndarray:
    """The nearest positive semi-definite matrix of a symmetric one (negative eigenvalues to 0)."""
    w, V = np.linalg.eigh(_sym(M))
    if w.min() >= 0.0:
        return _sym(M)
    return (V * np.maximum(w, 0.0)) @ V.T


def _check_cov(name: str, M: np.ndarray, d: int, *, definite: bool) -> np.ndarray:
    M = np.asarray(M, dtype=float)
    if M.shape != (d, d) or not np.all(np.isfinite(M)):
        raise ValueError(f"{name} must be a finite ({d}, {d}) matrix, got shape {M.shape}")
    if not np.allclose(M, M.T, rtol=0.0, atol=1e-10 * max(1.0, float(np.abs(M).max()))):
        raise ValueError(f"{name} must be symmetric")
    low = float(np.linalg.eigvalsh(_sym(M)).min())
    if (definite and low <= 0.0) or low < -1e-10 * max(1.0, float(np.abs(M).max())):
        raise ValueError(f"{name} must be positive {'definite' if definite else 'semi-definite'}")
    return _sym(M)


def pose_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The increment d (..., 26) with a = b (+) d: translation and angle differences, rotvec(q_a q_b^-1)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    dq = quat_multiply(a[..., 3:7], b[..., 3:7] * _CONJ)
    dq = np.where(dq[..., :1] < 0.0, -dq, dq)
    return np.concatenate([a[..., 0:3] - b[..., 0:3], quat_to_rotvec(dq), a[..., 7:] - b[..., 7:]], axis=-1)


@dataclass(frozen=True)
class Regime:
    """One Gaussian marginal of the angles: mean (20,) and covariance (20, 20)."""

    mean: np.ndarray
    cov: np.ndarray


def mixture(regimes: list[Regime], weights: np.ndarray) -> Regime:
    """The Gaussian with the mixture's mean and covariance (moment matching)."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    means = np.stack([r.mean for r in regimes])
    m = w @ means
    d = means - m
    C = np.einsum("k,kij->ij", w, np.stack([r.cov for r in regimes])) + (d.T * w) @ d
    return Regime(m, _sym(C))


@dataclass(frozen=True)
class GaussMarkov:
    """The angles' stationary prior: marginal N(mean, cov), change covariance ``change_cov`` (module docstring)."""

    mean: np.ndarray
    cov: np.ndarray
    change_cov: np.ndarray

    def __post_init__(self) -> None:
        m = np.asarray(self.mean, dtype=float)
        d = m.shape[0] if m.ndim == 1 else -1
        if d < 1 or not np.all(np.isfinite(m)):
            raise ValueError(f"mean must be a finite vector, got shape {m.shape}")
        object.__setattr__(self, "mean", m)
        object.__setattr__(self, "cov", _check_cov("cov", self.cov, d, definite=True))
        object.__setattr__(self, "change_cov", _check_cov("change_cov", self.change_cov, d, definite=False))
        A, S = self.transition(self.cov)
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "S", S)
        object.__setattr__(self, "_regime", Regime(self.mean, self.cov))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def transition(self, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A = I - Q C^-1 / 2 and S = Q - Q C^-1 Q / 4 (clipped to PSD) for the marginal covariance C = ``cov``."""
        if cov is self.cov and hasattr(self, "A"):
            return self.A, self.S  # type: ignore[attr-defined]
        Q = self.change_cov
        QCi = np.linalg.solve(cov, Q).T  # (C^-1 Q)^T = Q C^-1 for symmetric C, Q
        return np.eye(self.dim) - 0.5 * QCi, _psd(Q - 0.25 * QCi @ Q)

    def regime(self) -> Regime:
        return self._regime  # type: ignore[attr-defined]


@dataclass(frozen=True)
class PosePrior:
    """Everything the filter learns from training data: the angles' ``GaussMarkov`` and the global pose's dynamics.

    ``global_change_cov`` G1 (6, 6): covariance of the frame-to-frame change of the global pose
    (translation in m, rotation vector in rad); ``global_accel_cov`` G2 (6, 6): of its second difference.
    """

    angles: GaussMarkov
    global_change_cov: np.ndarray
    global_accel_cov: np.ndarray

    def __post_init__(self) -> None:
        if self.angles.dim != N_FINGER_ANGLES:
            raise ValueError(f"the angle prior must have {N_FINGER_ANGLES} dimensions, got {self.angles.dim}")
        object.__setattr__(self, "global_change_cov", _check_cov("global_change_cov", self.global_change_cov,
                                                                   N_GLOBAL, definite=False))
        object.__setattr__(self, "global_accel_cov", _check_cov("global_accel_cov", self.global_accel_cov,
                                                                  N_GLOBAL, definite=False))


class VarianceFactor:
    """Running estimate of the data term's variance factor s^2 = sum |r*|^2 / sum (n - p_eff).

    ``p_eff = tr(H (H + P0)^-1)``: the parameters the fit's data determine next to its own
    prior precision P0 (26,), so that hidden fingers (zero columns of J) count for nothing.
    Frames whose data determine nothing leave the estimate alone; 1 before any frame.
    """

    def __init__(self, prior_precision: np.ndarray) -> None:
        self.prior_precision = np.asarray(prior_precision, dtype=float)
        self._rr = 0.0
        self._dof = 0.0

    @property
    def value(self) -> float:
        return self._rr / self._dof if self._dof > 0 else 1.0

    def update(self, H: np.ndarray, rr: float, n: int) -> float:
        """Add one frame (data information H of the fit, |r*|^2, n residuals); return s^2."""
        p_eff = float(np.trace(np.linalg.solve(H + np.diag(self.prior_precision), H)))
        dof = n - p_eff
        if dof > 0:
            self._rr += float(rr)
            self._dof += dof
        return self.value


@dataclass(frozen=True)
class FilterStep:
    """One frame of ``PoseFilter``: the prediction (pose, covariance), posterior, transition Jacobian F_t.

    Covariances are over the error state [global (6), angles (20), velocity (6, constant
    velocity only)], the angles alone under ``motion="fit"``; ``velocity`` (6,) is the
    posterior velocity (zeros without one), ``predicted_velocity`` its prediction.
    """

    predicted_pose: np.ndarray
    predicted_cov: np.ndarray
    pose: np.ndarray
    cov: np.ndarray
    transition: np.ndarray
    predicted_velocity: np.ndarray
    velocity: np.ndarray


class PoseFilter:
    """Kalman filter on the pose under a ``PosePrior`` whose angle regime may change per frame (module docstring).

    ``start`` and ``step`` take the fit's optimum ``fit_pose`` (27,), its data term's
    Gauss-Newton Hessian ``H = J^T J`` (26, 26) and gradient ``g = J^T r*`` (26,) at it (J the
    keypoint rows' Jacobian w.r.t. the local increment, r* the weighted residuals), the
    variance factor ``s2`` and the regime (None: the pooled prior).
    """

    def __init__(self, prior: PosePrior, motion: str = "fit") -> None:
        if motion not in MOTIONS:
            raise ValueError(f"motion must be one of {', '.join(MOTIONS)}, got {motion!r}")
        self.prior = prior
        self.motion = motion
        self.lower = POSE_LOWER[7:]
        self.upper = POSE_UPPER[7:]
        n = {"fit": N_FINGER_ANGLES, "random-walk": N_INCREMENT, "constant-velocity": N_INCREMENT + N_GLOBAL}[motion]
        self.n = n
        self._pose: np.ndarray | None = None

    @property
    def _angles(self) -> slice:
        return slice(0, N_FINGER_ANGLES) if self.motion == "fit" else slice(N_GLOBAL, N_INCREMENT)

    def start(self, fit_pose: np.ndarray, H: np.ndarray, g: np.ndarray, s2: float = 1.0,
              regime: Regime | None = None) -> FilterStep:
        regime = regime or self.prior.angles.regime()
        P = np.zeros((self.n, self.n))
        P[self._angles, self._angles] = regime.cov
        pose = np.array(fit_pose, dtype=float)
        pose[7:] = regime.mean
        if self.motion != "fit":
            P[:N_GLOBAL, :N_GLOBAL] = np.diag(START_GLOBAL_SD**2)
        if self.motion == "constant-velocity":
            P[N_INCREMENT:, N_INCREMENT:] = self.prior.global_change_cov
        self._regime = regime
        self._velocity = np.zeros(N_GLOBAL)
        return self._update(pose, P, np.eye(self.n), np.zeros(N_GLOBAL), fit_pose, H, g, s2)

    def step(self, fit_pose: np.ndarray, H: np.ndarray, g: np.ndarray, s2: float = 1.0,
             regime: Regime | None = None, *, linearize=None, iterations: int = 0) -> FilterStep:
        """Predict under ``regime``, update with the fit's data term; then ``iterations`` times
        re-linearise the data at the posterior (``linearize(pose) -> (H, g)``, an iterated
        Kalman update: the quadratic about x* is poor where the posterior lies far from it)."""
        pose, P, F, v = self.predict(regime)
        self._regime = regime or self.prior.angles.regime()
        step = self._update(pose, P, F, v, fit_pose, H, g, s2)
        for _ in range(iterations):
            at = step.pose
            Hi, gi = linearize(at)
            step = self._update(pose, P, F, v, at, Hi, gi, s2)
        return step

    def predict(self, regime: Regime | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Predicted nominal pose, error covariance, transition Jacobian F_t and velocity; the state is unchanged."""
        if self._pose is None:
            raise RuntimeError("call start() before step()")
        regime = regime or self.prior.angles.regime()
        A, S = self.prior.angles.transition(regime.cov)
        theta = self._pose[7:]
        delta = np.zeros(N_INCREMENT)
        delta[N_GLOBAL:] = regime.mean + A @ (theta - self._regime.mean) - theta
        F = np.eye(self.n)
        W = np.zeros((self.n, self.n))
        ia = self._angles
        F[ia, ia] = A
        W[ia, ia] = S
        if self.motion == "random-walk":
            W[:N_GLOBAL, :N_GLOBAL] = self.prior.global_change_cov
        elif self.motion == "constant-velocity":
            delta[:N_GLOBAL] = self._velocity
            F[:N_GLOBAL, N_INCREMENT:] = np.eye(N_GLOBAL)
            W[N_INCREMENT:, N_INCREMENT:] = self.prior.global_accel_cov
        pose = apply_increment(self._pose, delta)
        return pose, _sym(F @ self._cov @ F.T + W), F, self._velocity.copy()

    def _update(self, pose: np.ndarray, P: np.ndarray, F: np.ndarray, v: np.ndarray, fit_pose: np.ndarray,
                H: np.ndarray, g: np.ndarray, s2: float) -> FilterStep:
        e = pose_difference(fit_pose, pose)
        if self.motion == "fit":
            e[:N_GLOBAL] = 0.0  # the data term is conditioned on the fit's global pose
        H26 = np.asarray(H, dtype=float) / s2
        b26 = H26 @ e - np.asarray(g, dtype=float) / s2
        if self.motion == "fit":
            Hn, b = H26[N_GLOBAL:, N_GLOBAL:], b26[N_GLOBAL:]
        else:
            Hn = np.zeros((self.n, self.n))
            Hn[:N_INCREMENT, :N_INCREMENT] = H26
            b = np.zeros(self.n)
            b[:N_INCREMENT] = b26
        M = np.eye(self.n) + P @ Hn
        sol = np.linalg.solve(M, np.column_stack([P @ b, P]))
        d, cov = sol[:, 0], _sym(sol[:, 1:])
        delta = np.zeros(N_INCREMENT)
        if self.motion == "fit":
            delta[N_GLOBAL:] = d
            out = np.array(fit_pose, dtype=float)
            out[7:] = pose[7:] + d
        else:
            delta = d[:N_INCREMENT]
            out = apply_increment(pose, delta)
        out[7:] = np.clip(out[7:], self.lower, self.upper)
        velocity = v + d[N_INCREMENT:] if self.motion == "constant-velocity" else np.zeros(N_GLOBAL)
        self._pose, self._cov, self._velocity = out, cov, velocity
        return FilterStep(pose, P, out.copy(), cov, F, v, velocity.copy())


__all__ = ["MOTIONS", "FilterStep", "GaussMarkov", "PoseFilter", "PosePrior", "Regime", "VarianceFactor",
           "mixture", "pose_difference"]
