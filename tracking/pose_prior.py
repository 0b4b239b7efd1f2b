"""A learnt Gauss-Markov prior on the hand pose and its Kalman filter (pure numerics).

Angles. The prior on the 20 finger angles x_t (learnt by ``formats.priors_file`` from every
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
robust tracker's choices, not calibrated noise, and s^2, the median over recent frames of
|r*|^2 / (n - p_eff) (n residuals, p_eff the fit's effective number of parameters), rescales
them to the residuals actually seen. About p-, with e = x* (-) p-, this is information
H = J^T J / s^2 and information vector b = (H e - J^T r* / s^2). Where the keypoints pin
a coordinate (large H) the data wins; an angle of a hidden finger (zero rows and columns in
H) takes its prediction, moved through P's correlations by what the visible fingers show.
The update never inverts P-: with M = I + P- H, d = M^-1 P- b and P = M^-1 P-.
Angles are clipped to the joint limits after each update.

Every step returns what a Rauch-Tung-Striebel backward pass needs (``FilterStep``).

The per-frame algebra (``PoseFilter.predict``, its update and re-linearisation test,
``GaussMarkov.transition``, ``VarianceFactor.update``, ``pose_difference`` of one pair) runs
in compiled kernels (``tracking.kernels.pose_filter``, ``kernels.hand.pose_difference``): ~60
numpy calls a frame on 20-32-dimensional matrices cost more than their arithmetic. Their numpy
references are in ``tests/reference/pose_prior.py``, apart from those that run here too where a
matrix is singular or numba is not wanted (``*_numpy``, ``_pose_difference_1``);
``tests/test_kernels.py`` compares the two.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from handreplay.tracking import kernels
from handreplay.tracking.hand_model import (
    N_FINGER_ANGLES,
    N_INCREMENT,
    POSE_LOWER,
    POSE_UPPER,
    apply_increment,
    kernel_array,
)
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
    M = _sym(M)
    try:  # the common case, at a fraction of an eigendecomposition's cost
        np.linalg.cholesky(M)
        return M
    except np.linalg.LinAlgError:
        pass
    w, V = np.linalg.eigh(M)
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
    if a.ndim == 1 and b.ndim == 1 and a.shape == b.shape == (7 + N_FINGER_ANGLES,):
        out = np.empty(N_INCREMENT)  # one pair: compiled (kernels.hand.pose_difference; reference _pose_difference_1)
        kernels.hand.pose_difference(kernel_array(a), kernel_array(b), out)
        return out
    if a.ndim == 1 and b.ndim == 1:
        return _pose_difference_1(a, b)
    dq = quat_multiply(a[..., 3:7], b[..., 3:7] * _CONJ)
    dq = np.where(dq[..., :1] < 0.0, -dq, dq)
    return np.concatenate([a[..., 0:3] - b[..., 0:3], quat_to_rotvec(dq), a[..., 7:] - b[..., 7:]], axis=-1)


def _pose_difference_1(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``pose_difference`` of one pair, in scalar arithmetic: the reference of ``kernels.hand.pose_difference``."""
    aw, ax, ay, az = a[3:7]
    bw, bx, by, bz = b[3:7]
    # q_a * conj(q_b)
    w = aw * bw + ax * bx + ay * by + az * bz
    x = -aw * bx + ax * bw - ay * bz + az * by
    y = -aw * by + ax * bz + ay * bw - az * bx
    z = -aw * bz - ax * by + ay * bx + az * bw
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    n = float(np.sqrt(w * w + x * x + y * y + z * z))
    w, x, y, z = w / n, x / n, y / n, z / n
    s = float(np.sqrt(x * x + y * y + z * z))
    scale = 2.0 * float(np.arctan2(s, w)) / s if s > 1e-9 else 2.0 / max(w, 1e-12)
    out = np.empty(N_INCREMENT)
    out[0:3] = a[0:3] - b[0:3]
    out[3], out[4], out[5] = x * scale, y * scale, z * scale
    out[6:] = a[7:] - b[7:]
    return out


@dataclass(frozen=True)
class Regime:
    """One Gaussian marginal of the angles: mean (20,) and covariance (20, 20)."""

    mean: np.ndarray
    cov: np.ndarray


def mixture(regimes: list[Regime], weights: np.ndarray) -> Regime:
    """The Gaussian with the mixture's mean and covariance (moment matching)."""
    return mixture_of(np.stack([r.mean for r in regimes]), np.stack([r.cov for r in regimes]), weights)


def mixture_of(means: np.ndarray, covs: np.ndarray, weights: np.ndarray) -> Regime:
    """``mixture`` of components given as stacked means (K, d) and covariances (K, d, d)."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    keep = w > 0.0
    w, means, covs = w[keep], means[keep], covs[keep]
    m = w @ means
    d = means - m
    C = np.tensordot(w, covs, axes=1) + (d.T * w) @ d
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
        A, S = self.transition_numpy(self.cov)  # numpy: constructing a prior does not import numba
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
        d = self.dim
        A, S = np.empty((d, d)), np.empty((d, d))
        status = kernels.pose_filter.gauss_markov_transition(kernel_array(cov), kernel_array(self.change_cov), A, S)
        if status < 0:  # C singular: the reference raises as numpy does
            return self.transition_numpy(cov)
        return A, (S if status > 0 else _psd(S))

    def transition_numpy(self, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``transition`` in numpy (the reference of ``kernels.pose_filter.gauss_markov_transition``)."""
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


VARIANCE_WINDOW = 25
"""Frames in ``VarianceFactor``'s median (about a second of video): few enough that a track's drift in noise
is followed, enough that no frame moves it far."""


class VarianceFactor:
    """Robust running estimate of the data term's variance factor s^2: the median over the last
    ``window`` frames of each frame's own, median-unbiased estimate

        s_t^2 = |r*_t|^2 / (k_t m(k_t)),   k_t = n_t - p_eff,t,   m(k) = (1 - 2 / (9 k))^3

    (|r*_t|^2 / s^2 ~ chi-square with k_t degrees of freedom, whose median is about k m(k): Wilson and
    Hilferty, 1931), so that the median of frames with the same noise is s^2 whatever their k.

    ``p_eff = tr(H (H + P0)^-1)``: the parameters the fit's data determine next to its own
    prior precision P0 (26,), so that hidden fingers (zero columns of J) count for nothing.
    Frames with k_t < 1 (the data determine next to nothing beyond the fit's parameters; m(k) fails
    there) leave the estimate alone; 1 before any frame.

    Why a median and not the pooled ratio sum |r*|^2 / sum (n - p_eff) over the track: one frame
    whose keypoints hold a confident outlier at full weight (the first frame of a track, which no
    gate judges, or one with fewer keypoints than the gate needs) has |r*|^2 hundreds of times an
    inlier frame's, and in the pooled ratio it set s^2 for the rest of the track: DexYCB training
    subject 01 with 5 % outliers, s^2 = 3.4 against 0.15 clean after the first frame, still twice
    the clean value 40 frames later, the data so under-weighted that the filter kept an error the
    free fit had left (docs/TRACKERS.md). The price: over 25 frames of k = 34 the median's spread
    is about 6 % against the pooled ratio's 1.5 % over 200.
    """

    def __init__(self, prior_precision: np.ndarray, window: int = VARIANCE_WINDOW) -> None:
        if int(window) < 1:
            raise ValueError(f"the variance window must hold at least one frame, got {window!r}")
        self.prior_precision = np.asarray(prior_precision, dtype=float)
        self.window = int(window)
        self._ratios: deque[float] = deque(maxlen=self.window)
        self._value = 1.0
        self.p_eff = 0.0
        """The last frame's effective number of parameters."""

    @property
    def value(self) -> float:
        return self._value

    def update(self, H: np.ndarray, rr: float, n: int) -> float:
        """Add one frame (data information H of the fit, |r*|^2, n residuals); return s^2."""
        p_eff = float(kernels.pose_filter.effective_parameters(kernel_array(H), kernel_array(self.prior_precision)))
        if not np.isfinite(p_eff):  # singular or not finite: as the reference has it (numpy raises or gives nan)
            p_eff = effective_parameters_numpy(H, self.prior_precision)
        self.p_eff = p_eff
        dof = n - p_eff
        if dof >= 1.0 and np.isfinite(rr):
            self._ratios.append(float(rr) / (dof * (1.0 - 2.0 / (9.0 * dof)) ** 3))
            self._value = _median(self._ratios)
        return self.value


def _median(values: deque[float]) -> float:
    """The median of a few floats (np.median's generality costs more than sorting 25 of them)."""
    s = sorted(values)
    k = len(s)
    return s[k // 2] if k % 2 else 0.5 * (s[k // 2 - 1] + s[k // 2])


def effective_parameters_numpy(H: np.ndarray, prior_precision: np.ndarray) -> float:
    """p_eff = tr(H (H + P0)^-1) of ``VarianceFactor`` in numpy (the reference of
    ``kernels.pose_filter.effective_parameters``)."""
    H = np.asarray(H, dtype=float)
    return float(np.trace(np.linalg.solve(H + np.diag(np.asarray(prior_precision, dtype=float)), H)))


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
    restart: bool = False
    """True where the filter (re)started: on its first frame and after ``relocate``; a backward
    pass stops there (the prediction did not come from the previous frame's posterior)."""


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
        # The compiled kernels' view of the constants: motion code, limits, the global pose's covariance.
        self._code = MOTIONS.index(motion)
        self._limits = (kernel_array(self.lower), kernel_array(self.upper))
        self._global_cov = kernel_array({"fit": np.zeros((N_GLOBAL, N_GLOBAL)), "random-walk": prior.global_change_cov,
                                 "constant-velocity": prior.global_accel_cov}[motion])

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
        self._relocated = True
        return self._update(pose, P, np.eye(self.n), np.zeros(N_GLOBAL), fit_pose, H, g, s2)

    def relocate(self, pose: np.ndarray) -> None:
        """Continue from ``pose`` (27,) on the next step (a recovered track, a new hand shape): the nominal
        state moves there, its velocity to 0, its covariance stays."""
        if self._pose is None:
            raise RuntimeError("call start() before relocate()")
        self._pose = np.array(pose, dtype=float)
        self._pose[7:] = np.clip(self._pose[7:], self.lower, self.upper)
        self._velocity = np.zeros(N_GLOBAL)
        self._relocated = True

    def step(self, fit_pose: np.ndarray, H: np.ndarray, g: np.ndarray, s2: float = 1.0,
             regime: Regime | None = None, *, linearize=None, iterations: int = 0,
             tolerance: float = 1.0, inflation: float = 1.0) -> FilterStep:
        """Predict under ``regime``, update with the fit's data term; then up to ``iterations`` times
        re-linearise the data at the posterior (``linearize(pose) -> (H, g)``: an iterated Kalman
        update, for where the posterior lies far from the point the quadratic was taken at).

        A re-linearisation is skipped while the posterior d from that point costs the data at most
        ``tolerance`` (default 1: one standard deviation of the data), d^T H d / s^2 <= tolerance:
        there the quadratic is as good as the data themselves.

        ``inflation`` kappa >= 1 widens this frame's marginal covariance to kappa C_t (the prior steps aside,
        ``tracking.prior_fusion``): A_t = I - Q C_t^-1 / (2 kappa) pulls the angles less towards m_t, while
        the change covariance Q, the smoothness the prior learnt, stays.
        """
        if inflation != 1.0:  # the marginal widened: a hidden or ambiguous angle is pulled less to its mean
            base = regime or self.prior.angles.regime()
            regime = Regime(base.mean, inflation * base.cov)
        pose, P, F, v = self.predict(regime)
        self._regime = regime or self.prior.angles.regime()
        step = self._update(pose, P, F, v, fit_pose, H, g, s2)
        at, Ha = fit_pose, np.asarray(H, dtype=float)
        for _ in range(iterations):
            # d^T H d / s2 of d = posterior (-) linearisation point (global part 0 under "fit"):
            # see tests/reference/pose_prior.gate
            gate = kernels.pose_filter.filter_gate(step.pose, kernel_array(at), kernel_array(Ha), self._code)
            if float(gate) / s2 <= tolerance:
                break
            at = step.pose
            Ha, gi = linearize(at)
            step = self._update(pose, P, F, v, at, Ha, gi, s2)
        return step

    def predict(self, regime: Regime | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Predicted nominal pose, error covariance, transition Jacobian F_t and velocity; the state is unchanged.

        Compiled (``kernels.pose_filter.filter_predict``); ``tests/reference/pose_prior.predict`` is the reference."""
        if self._pose is None:
            raise RuntimeError("call start() before step()")
        regime = regime or self.prior.angles.regime()
        A, S = self.prior.angles.transition(regime.cov)
        pose, P, F = np.empty(7 + N_FINGER_ANGLES), np.empty((self.n, self.n)), np.empty((self.n, self.n))
        kernels.pose_filter.filter_predict(kernel_array(self._pose), kernel_array(self._cov), kernel_array(self._velocity),
                                           kernel_array(A), kernel_array(S), kernel_array(regime.mean),
                                           kernel_array(self._regime.mean), self._global_cov, self._code, pose, P, F)
        return pose, P, F, self._velocity.copy()

    def _update(self, pose: np.ndarray, P: np.ndarray, F: np.ndarray, v: np.ndarray, fit_pose: np.ndarray,
                H: np.ndarray, g: np.ndarray, s2: float) -> FilterStep:
        """The update (module docstring), compiled (``kernels.pose_filter.filter_update``); ``_update_numpy`` is the
        reference."""
        out, cov, velocity = np.empty(7 + N_FINGER_ANGLES), np.empty((self.n, self.n)), np.empty(N_GLOBAL)
        pose, P = kernel_array(pose), kernel_array(P)
        if not kernels.pose_filter.filter_update(pose, P, kernel_array(fit_pose), kernel_array(H), kernel_array(g),
                                                 float(s2), self._code, *self._limits, kernel_array(v), out, cov,
                                                 velocity):
            return self._update_numpy(pose, P, F, v, fit_pose, H, g, s2)  # I + P H singular: numpy raises
        self._pose, self._cov, self._velocity = out, cov, velocity
        restart, self._relocated = self._relocated, False
        return FilterStep(pose, P, out.copy(), cov, F, v, velocity.copy(), restart)

    def _update_numpy(self, pose: np.ndarray, P: np.ndarray, F: np.ndarray, v: np.ndarray, fit_pose: np.ndarray,
                      H: np.ndarray, g: np.ndarray, s2: float) -> FilterStep:
        """``_update`` in numpy (the reference of ``kernels.pose_filter.filter_update``)."""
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
        restart, self._relocated = self._relocated, False
        return FilterStep(pose, P, out.copy(), cov, F, v, velocity.copy(), restart)



# -- learning ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class LearntPrior:
    """A ``PosePrior`` learnt from training poses, with the pooled PPCA it holds and how q was chosen."""

    mean: np.ndarray
    """(20,) mean angles."""
    W: np.ndarray
    """(20, q) PPCA loading matrix of the angles."""
    sigma2: float
    change_cov: np.ndarray
    global_change_cov: np.ndarray
    global_accel_cov: np.ndarray
    heldout_loglik: dict[int, float]
    """Mean held-out log-likelihood per frame of each candidate q (leave one group out)."""

    @property
    def n_components(self) -> int:
        return int(self.W.shape[1])

    @property
    def cov(self) -> np.ndarray:
        return self.W @ self.W.T + self.sigma2 * np.eye(self.W.shape[0])

    def pose_prior(self) -> PosePrior:
        return PosePrior(GaussMarkov(self.mean, self.cov, self.change_cov), self.global_change_cov,
                         self.global_accel_cov)


def second_moment(X: np.ndarray) -> np.ndarray:
    """E[x x^T] over the rows of X (changes are modelled with zero mean)."""
    X = np.asarray(X, dtype=float)
    return _sym(X.T @ X / max(len(X), 1))


def learn_pose_prior(sequences: list[np.ndarray], groups: list[str], *, n_components: int | None = None,
                     candidates: tuple[int, ...] | None = None) -> LearntPrior:
    """Learn the pose prior from training sequences of poses (each (T_i, 27), consecutive frames).

    The angles' PPCA is fitted in closed form (``ppca.ppca_ml``) to every frame; its latent
    dimension q is ``n_components`` or, by default, the candidate with the highest mean
    held-out log-likelihood per frame when each group (a subject) is left out in turn
    (leave one sequence out when there is only one group). Q, G1 and G2 are the second
    moments of the frames' first differences (angles, global increment) and of the global
    increment's differences, over consecutive frames of each sequence.
    """
    from handreplay.tracking.ppca import gaussian_loglik, max_components, ppca_ml

    if len(sequences) != len(groups) or not sequences:
        raise ValueError("need one group name per sequence, and at least one sequence")
    seqs = [np.asarray(s, dtype=float) for s in sequences]
    for s in seqs:
        if s.ndim != 2 or s.shape[1] != 7 + N_FINGER_ANGLES or len(s) < 3 or not np.all(np.isfinite(s)):
            raise ValueError(f"each sequence must be finite (T >= 3, 27) poses, got shape {s.shape}")
    X = np.concatenate([s[:, 7:] for s in seqs])
    dA = np.concatenate([np.diff(s[:, 7:], axis=0) for s in seqs])
    dG = [pose_difference(s[1:], s[:-1])[:, :N_GLOBAL] for s in seqs]
    G1 = second_moment(np.concatenate(dG))
    G2 = second_moment(np.concatenate([np.diff(d, axis=0) for d in dG]))
    q_max = max_components(len(X), N_FINGER_ANGLES)
    names = sorted(set(groups))
    folds = names if len(names) > 1 else [str(i) for i in range(len(seqs))]
    fold_of = np.array(groups if len(names) > 1 else [str(i) for i in range(len(seqs))])
    lengths = [len(s) for s in seqs]
    frame_fold = np.repeat(fold_of, lengths)
    heldout: dict[int, float] = {}
    if n_components is None and len(folds) > 1:
        for q in candidates or tuple(range(1, q_max + 1)):
            if not 1 <= q <= q_max:
                continue
            scores = []
            for f in folds:
                train, test = X[frame_fold != f], X[frame_fold == f]
                if len(train) <= q + 1 or not len(test):
                    continue
                ml = ppca_ml(train, q)
                scores.append(float(np.mean(gaussian_loglik(test, ml.mean, ml.W, max(ml.sigma2, 1e-12)))))
            if scores:
                heldout[q] = float(np.mean(scores))
        q = max(heldout, key=lambda k: heldout[k]) if heldout else min(4, q_max)
    else:
        q = n_components if n_components is not None else min(4, q_max)
    if not 1 <= q <= q_max:
        raise ValueError(f"n_components must be in 1..{q_max}, got {q}")
    ml = ppca_ml(X, q)
    if ml.sigma2 <= 0:
        raise ValueError("the training angles leave no residual variance (sigma2 = 0)")
    return LearntPrior(ml.mean, ml.W, float(ml.sigma2), second_moment(dA), G1, G2, heldout)


def mahalanobis_per_dim(X: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(x - m)^T C^-1 (x - m) / d per row: 1 on average for a calibrated Gaussian (chi-square / d)."""
    R = np.atleast_2d(np.asarray(X, dtype=float)) - mean
    if np.ndim(cov) == 2:
        sol = np.linalg.solve(cov, R.T).T
    else:
        sol = np.linalg.solve(cov, R[..., None])[..., 0]
    return np.einsum("ni,ni->n", R, sol) / R.shape[1]


__all__ = ["MOTIONS", "FilterStep", "GaussMarkov", "LearntPrior", "PoseFilter", "PosePrior", "Regime",
           "VARIANCE_WINDOW", "VarianceFactor", "learn_pose_prior", "mahalanobis_per_dim", "mixture", "mixture_of",
           "pose_difference", "second_moment"]
