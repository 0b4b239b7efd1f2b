"""Hand shape from 2D keypoints: bundle adjustment of a shape and the poses of a window of frames.

``bundle_adjust`` minimises, over the shape coordinates c of a ``ShapeModel`` and the poses
x_1..x_W of W frames,

    E(c, x) = sum_f sum_j c_fj log(1 + |u_j(x_f; shape(c)) - z_fj|^2 / s^2)           (keypoints)
            + 1/2 sum_f |theta_f - theta0_f|^2 / sigma_theta^2                         (pose prior)
            + 1/2 (c - m)^T Lambda (c - m)                                              (shape prior)

with the robust, confidence-weighted keypoint cost every tracker shares
(``keypoint_fit.log_likelihood``), a weak pull of each frame's finger angles to where they started
(it keeps hidden fingers where the tracker had them) and a Gaussian prior on the coordinates (the
model's prior, or the posterior of earlier windows). Damped Gauss-Newton on the IRLS model of the
Cauchy cost, as ``keypoint_fit.fit_keypoints``: pose steps on the 26-DoF local increment of
``hand_model.apply_increment`` (angles clipped to the joint limits), the shape step on c. The
normal equations have the block-arrow structure of bundle adjustment (Triggs et al. 2000,
"Bundle adjustment: a modern synthesis", section 6.1): each frame's 26 x 26 block couples only to
the shape, so the poses are eliminated frame by frame (Schur complement)

    S = H_cc - sum_f H_fc^T H_ff^-1 H_fc,     S dc = -(g_c - sum_f H_fc^T H_ff^-1 g_f),
    dx_f = -H_ff^-1 (g_f + H_fc dc),

and only the small k x k system S is solved jointly. The derivatives of the keypoints with respect
to c are analytic (``ShapeModel.local_jacobian``). ``S`` at the optimum, less the prior, is the information the window's
keypoints carry about the shape (returned, so that windows accumulate).

What one camera cannot see: the data term is exactly invariant to scaling the hand and its
translation together, (log size + log k, t k) (``shape_model`` module docstring). The log size is
therefore never estimated from keypoints: it stays where it is given (the model's prior mean, or a
size the user measured), which is the maximum a posteriori value, since its posterior equals its
prior. Depth then carries the relative size error. The proportions are observable from frames of
different poses, the more so the more the poses vary; ``ShapeEstimator`` reports their posterior
spread against the prior's.

``ShapeEstimator`` runs this online over a reservoir of keyframes: the first bundle adjustment over
the first ``first_frames`` usable frames, then one every ``window`` new keyframes over all kept
keyframes (every ``stride``-th usable frame, thinned to cover the whole track evenly), a bounded
number of times: the shape is refined ever more slowly, then stays. Frames of several cameras have
a schedule of their own (``VIEWS_SCHEDULE``), and only they move the shape along a residual model's
directions beyond its learnt components (``ShapeModel(residual=True)``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    N_INCREMENT,
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    apply_increment,
    project_keypoints,
    projected_jacobian_local,
)
from handreplay.tracking.keypoint_fit import MIN_DEPTH
from handreplay.tracking.rig import RigCamera
from handreplay.tracking.rotations import quat_to_matrix
from handreplay.tracking.shape_model import ShapeModel
from handreplay.tracking.tracker import Observation
from handreplay.tracking.views import pose_in_camera, rig_increment_jacobian, view_cameras


@dataclass(frozen=True)
class BundleResult:
    """The optimum of one bundle adjustment."""

    coordinates: np.ndarray
    """(1 + k,) shape coordinates [log size, a_1..a_k]; the log size as given."""
    poses: np.ndarray
    """(W, 27) poses of the window's frames under ``shape``."""
    shape: HandShape
    information: np.ndarray
    """(k, k) information of the window's keypoints about the proportions a (Schur complement at the
    optimum, prior excluded; poses marginalised)."""
    cost: float
    """Keypoint part of E at the optimum."""
    start_cost: float
    """Keypoint part of E at the start (given shape and poses)."""
    pixel_error: float
    """Mean pixel distance of the visible keypoints at the optimum."""
    iterations: int
    sigma_px: float
    """The Cauchy scale used (given or estimated)."""


def _robust(d: np.ndarray, conf: np.ndarray, sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Cauchy cost per frame (W,) and IRLS weights c / (1 + e) (W, 21) of residuals (W, 21, 2)."""
    e = np.einsum("wjk,wjk->wj", d, d) / (sigma_px * sigma_px)
    return np.sum(conf * np.log1p(e), axis=1), conf / (1.0 + e)


def _shape_columns(poses: np.ndarray, camera: Camera, model: ShapeModel, c: np.ndarray,
                   with_size: bool, shape: HandShape | None = None) -> np.ndarray:
    """d pixels / d c, (W, 42, n): the proportions' columns (``ShapeModel.local_jacobian``, analytic),
    after a first column for the log size when ``with_size`` (the joints scale with exp(c_0): dp/dc_0 = p)."""
    p, Jl = model.local_jacobian(c, poses[:, 7:], shape)
    R = quat_to_matrix(poses[:, 3:7])  # (W, 3, 3): hand-local -> camera
    X = p @ np.swapaxes(R, -1, -2) + poses[:, None, 0:3]
    cols = R[:, None] @ Jl  # (W, 21, 3, k)
    if with_size:
        cols = np.concatenate([(p @ np.swapaxes(R, -1, -2))[..., None], cols], axis=-1)
    return (camera.project_jacobian(X) @ cols).reshape(poses.shape[0], 42, -1)


def _view_pixels(x: np.ndarray, cameras: Sequence[RigCamera], shape: HandShape) -> np.ndarray:
    """Pixels (W, 21 V, 2) of rig-frame poses (W, 27) in every camera, camera by camera."""
    return np.concatenate([project_keypoints(pose_in_camera(x, rc), rc.camera, shape) for rc in cameras], axis=1)


def _view_jacobians(x: np.ndarray, cameras: Sequence[RigCamera], shape: HandShape) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (W, 21 V, 2) and their Jacobians (W, 21 V, 2, 26) w.r.t. the rig-frame local increment."""
    parts = [projected_jacobian_local(pose_in_camera(x, rc), rc.camera, shape) for rc in cameras]
    return (np.concatenate([uv for uv, _ in parts], axis=1),
            np.concatenate([rig_increment_jacobian(J, rc) for (_, J), rc in zip(parts, cameras)], axis=1))


def _view_shape_columns(x: np.ndarray, cameras: Sequence[RigCamera], model: ShapeModel, c: np.ndarray,
                        with_size: bool, shape: HandShape) -> np.ndarray:
    """``_shape_columns`` (W, 42 V, n) of every camera: the shape moves the hand-local joints, which each camera sees
    through its own view of the pose."""
    return np.concatenate([_shape_columns(pose_in_camera(x, rc), rc.camera, model, c, with_size, shape)
                           for rc in cameras], axis=1)


def _rig_of(camera: Camera | Sequence[RigCamera], keypoints: np.ndarray, confidence: np.ndarray, W: int
            ) -> tuple[list[RigCamera], np.ndarray, np.ndarray]:
    """The cameras and the keypoints (W, 21 V, 2), confidences (W, 21 V) stacked camera by camera."""
    z = np.asarray(keypoints, dtype=float)
    conf = np.asarray(confidence, dtype=float)
    if isinstance(camera, Camera):
        cameras = [RigCamera(camera)]
        if z.shape != (W, 21, 2) or conf.shape != (W, 21):
            raise ValueError(f"keypoints (W, 21, 2) and confidence (W, 21) must match {W} poses, got {z.shape}, {conf.shape}")
        return cameras, z, conf
    cameras = list(camera)
    V = len(cameras)
    if not cameras or not cameras[0].is_origin:
        raise ValueError("the cameras of a bundle adjustment start with camera 0, at the rig's origin")
    if z.shape != (W, V, 21, 2) or conf.shape != (W, V, 21):
        raise ValueError(f"keypoints (W, {V}, 21, 2) and confidence (W, {V}, 21) must match {W} poses and {V} cameras, "
                         f"got {z.shape}, {conf.shape}")
    return cameras, z.reshape(W, V * 21, 2), conf.reshape(W, V * 21)


def bundle_adjust(
    poses: np.ndarray,
    keypoints: np.ndarray,
    confidence: np.ndarray,
    camera: Camera | Sequence[RigCamera],
    model: ShapeModel,
    coordinates: np.ndarray,
    prior_mean: np.ndarray | None = None,
    prior_information: np.ndarray | None = None,
    *,
    estimate_size: bool = False,
    sigma_px: float | None = None,
    min_sigma_px: float = 0.5,
    angle_sigma: float = 2.0,
    iterations: int = 15,
    tolerance: float = 1e-4,
) -> BundleResult:
    """Fit the shape coordinates and the W poses (W, 27) to W frames of keypoints (module docstring).

    ``keypoints`` (W, 21, 2) px and ``confidence`` (W, 21) (0: hidden). The shape prior is
    N(``prior_mean``, ``prior_information``^-1) over the proportions a (default: the model's prior);
    ``coordinates`` (1 + k,) is the start. The log size stays at ``coordinates[0]`` unless
    ``estimate_size`` (then it has the model's size prior; the keypoints cannot move it, which the
    tests check). ``sigma_px`` is the Cauchy scale s; None estimates it from the window's own
    residuals at the start, s = sqrt(2) median|r| / sqrt(2 ln 2) (for Gaussian noise of std sigma per
    coordinate the median distance is sigma sqrt(2 ln 2), and s = sqrt(2) sigma gives the Cauchy cost
    the Gaussian's curvature at zero), at least ``min_sigma_px``: the keypoints then weigh what their
    noise allows, whether they come from a simulation with 1 px of noise or a detector with 5 (a fixed
    4 px let the prior outweigh DexYCB's 1 px keypoints). ``angle_sigma`` is loose (2 rad): a tighter
    pull to the tracker's angles kept the shape near where it started. Stops after ``iterations`` or when an
    accepted step lowers E by less than ``tolerance`` (relative).

    Several cameras: ``camera`` the rig's cameras (camera 0 first, at the origin), ``keypoints`` (W, V, 21, 2)
    and ``confidence`` (W, V, 21) every camera's; the keypoint term sums over the cameras, each projecting
    the rig-frame poses through its own pose (``tracking.views``). Two cameras see the hand's size.
    """
    x = np.array(np.atleast_2d(poses), dtype=float)
    W = x.shape[0]
    cameras, z, conf = _rig_of(camera, keypoints, confidence, W)
    n_rows = 2 * z.shape[1]
    z = np.where(conf[..., None] > 0, z, 0.0)
    c = np.array(coordinates, dtype=float)
    k = model.n_coordinates - 1
    mean = np.zeros(k) if prior_mean is None else np.asarray(prior_mean, dtype=float)
    info0 = np.diag(model.prior_precision()[1:]) if prior_information is None else np.asarray(prior_information, float)
    free = np.arange(0 if estimate_size else 1, k + 1)
    # The prior over the free coordinates (the size's own prior only when it is estimated).
    P = np.zeros((free.size, free.size))
    P[-k:, -k:] = info0
    centre = np.concatenate([[model.log_size_mean_], mean])[free]
    if estimate_size:
        P[0, 0] = model.prior_precision()[0]
    theta0 = x[:, 7:].copy()
    w_theta = 1.0 / angle_sigma**2
    shapes: dict[bytes, HandShape] = {}

    def shape_at(cs: np.ndarray) -> HandShape:
        key = cs.tobytes()
        if key not in shapes:
            if len(shapes) > 2:
                shapes.clear()
            shapes[key] = model.shape(cs)
        return shapes[key]

    vis = conf > 0
    if sigma_px is None:
        r0 = np.linalg.norm(_view_pixels(x, cameras, shape_at(c)) - z, axis=-1)[vis]
        sigma_px = max(float(min_sigma_px), float(np.sqrt(2.0) * np.median(r0) / np.sqrt(2.0 * np.log(2.0)))
                       if r0.size else float(min_sigma_px))

    def total(xs: np.ndarray, cs: np.ndarray) -> tuple[float, float]:
        data, _ = _robust(_view_pixels(xs, cameras, shape_at(cs)) - z, conf, sigma_px)
        dc = cs[free] - centre
        dt = xs[:, 7:] - theta0
        return float(data.sum()), float(data.sum() + 0.5 * dc @ P @ dc + 0.5 * w_theta * np.sum(dt * dt))

    data_cost, cost = total(x, c)
    start_cost = data_cost
    lam = 1e-3
    n_iter = 0
    eye = np.eye(N_INCREMENT)
    for n_iter in range(1, iterations + 1):  # noqa: B007 (the count is read after the loop)
        shape = shape_at(c)
        uv, Jp = _view_jacobians(x, cameras, shape)
        Js = _view_shape_columns(x, cameras, model, c, estimate_size, shape)
        d = (uv - z).reshape(W, n_rows)
        _, wk = _robust(uv - z, conf, sigma_px)
        ww = 2.0 * np.repeat(wk, 2, axis=1) / (sigma_px * sigma_px)  # (W, 42 V)
        Jp = Jp.reshape(W, n_rows, N_INCREMENT)
        JpW = np.swapaxes(Jp * ww[..., None], 1, 2)  # (W, 26, 42 V)
        Hpp = JpW @ Jp
        Hpp[:, 6:, 6:] += w_theta * np.eye(20)
        Hps = JpW @ Js
        Hss_data = np.einsum("wri,wrj->ij", Js * ww[..., None], Js)
        gp = (JpW @ d[..., None])[..., 0]
        gp[:, 6:] += w_theta * (x[:, 7:] - theta0)
        gs = np.einsum("wri,wr->i", Js * ww[..., None], d) + P @ (c[free] - centre)
        Hss = Hss_data + P
        converged = True
        while lam < 1e8:
            App = Hpp + lam * (np.einsum("wii->wi", Hpp)[:, :, None] * eye + 1e-9 * eye)
            Ass = Hss + lam * np.diag(np.diag(Hss) + 1e-9)
            X = np.linalg.solve(App, np.concatenate([Hps, gp[..., None]], axis=2))
            S = Ass - np.einsum("wic,wid->cd", Hps, X[:, :, :-1])
            bs = gs - np.einsum("wic,wi->c", Hps, X[:, :, -1])
            dc = -np.linalg.solve(S, bs)
            dp = -(X[:, :, -1] + np.einsum("wic,c->wi", X[:, :, :-1], dc))
            c_trial = c.copy()
            c_trial[free] += dc
            x_trial = apply_increment(x, dp)
            x_trial[:, 7:] = np.clip(x_trial[:, 7:], POSE_LOWER[7:], POSE_UPPER[7:])
            trial_data, trial_cost = total(x_trial, c_trial) if np.all(x_trial[:, 2] > MIN_DEPTH) else (0.0, np.inf)
            if trial_cost < cost:
                converged = cost - trial_cost <= tolerance * cost
                x, c, cost, data_cost = x_trial, c_trial, trial_cost, trial_data
                lam = max(lam * 0.3, 1e-9)
                break
            lam *= 10.0
        if converged:
            break
    # The information at the last linearisation (one small step from the optimum when converged):
    # the proportions' block of the undamped Schur complement, prior excluded.
    Hpp_reg = Hpp + 1e-9 * eye
    Hps_a = Hps[:, :, free.size - k:]
    information = Hss_data[free.size - k:, free.size - k:] - np.einsum(
        "wic,wid->cd", Hps_a, np.linalg.solve(Hpp_reg, Hps_a))
    information = 0.5 * (information + information.T)
    shape = shape_at(c)
    uv = _view_pixels(x, cameras, shape)
    px = float(np.linalg.norm(uv - z, axis=-1)[vis].mean()) if vis.any() else float("nan")
    return BundleResult(coordinates=c, poses=x, shape=shape, information=information, cost=data_cost,
                        start_cost=start_cost, pixel_error=px, iterations=n_iter,
                        sigma_px=float(sigma_px))


def _information(x: np.ndarray, z: np.ndarray, conf: np.ndarray, camera: Camera, shape: HandShape, Js: np.ndarray,
                 sigma_px: float, w_theta: float) -> np.ndarray:
    """The keypoints' information about the proportions (columns ``Js`` (W, 42, k)) with the poses
    marginalised (Schur complement)."""
    W = x.shape[0]
    uv, Jp = projected_jacobian_local(x, camera, shape)
    _, wk = _robust(uv - z, conf, sigma_px)
    ww = 2.0 * np.repeat(wk, 2, axis=1) / (sigma_px * sigma_px)
    Jp = Jp.reshape(W, 42, N_INCREMENT)
    Hpp = np.einsum("wri,wr,wrj->wij", Jp, ww, Jp)
    Hpp[:, 6:, 6:] += w_theta * np.eye(20)
    Hpp += 1e-9 * np.eye(N_INCREMENT)
    Hps = np.einsum("wri,wr,wrj->wij", Jp, ww, Js)
    Hss = np.einsum("wri,wr,wrj->ij", Js, ww, Js)
    S = Hss - np.einsum("wic,wid->cd", Hps, np.linalg.solve(Hpp, Hps))
    return 0.5 * (S + S.T)


@dataclass(frozen=True)
class ShapeUpdate:
    """A new shape from one bundle adjustment (``ShapeEstimator.observe``)."""

    shape: HandShape
    coordinates: np.ndarray
    """(1 + k,) [log size, a_1..a_k]."""
    pose: np.ndarray
    """(27,) the last window frame's pose under the new shape (the frame ``observe`` was given)."""
    frames: int
    """Keyframes in this bundle adjustment (the reservoir)."""
    window: int
    """Frames in this bundle adjustment (the same: every keyframe kept)."""
    pixel_error: float
    """Mean pixel error of the window's visible keypoints after the adjustment."""
    start_pixel_error: float
    """The same before it (the tracker's poses with the previous shape)."""
    posterior_std_ratio: np.ndarray
    """(k,) posterior std of each proportion over its prior std: 1 = the keypoints said nothing."""
    size_observed: bool = False
    """False: the size is the prior's (one camera cannot see it), or the one the user gave; True: estimated
    from several cameras' keypoints."""


@dataclass(frozen=True)
class Schedule:
    """When ``ShapeEstimator`` adjusts (its docstring): after ``first_frames`` usable frames, then every
    ``window`` new keyframes (every ``stride``-th usable frame), over at most ``max_keyframes``, at most
    ``max_windows`` times (None: without end)."""

    first_frames: int
    window: int
    stride: int
    max_keyframes: int
    max_windows: int | None

    def __post_init__(self) -> None:
        if self.first_frames < 1 or self.window < 1 or self.stride < 1 or self.max_keyframes < max(self.first_frames, 2):
            raise ValueError("first_frames, window and stride must be >= 1 and max_keyframes >= first_frames")
        if self.max_windows is not None and self.max_windows < 1:
            raise ValueError(f"max_windows must be >= 1 or None, got {self.max_windows}")


VIEWS_SCHEDULE = Schedule(first_frames=2, window=4, stride=1, max_keyframes=48, max_windows=16)
"""Frames of several cameras: each shows the hand's size and, triangulated, most of its proportions, so
the shape is worth adjusting early and often (chosen on the training subjects' two-camera copies, leaving
each subject out of the shape model it was measured with: docs/SHAPE.md)."""


class ShapeEstimator:
    """Online shape estimation by repeated bundle adjustment over a reservoir of keyframes (module docstring).

    ``observe(pose, observation)`` takes each frame the tracker estimated (its pose under the current
    ``shape``); a frame showing fewer than ``min_visible`` keypoints is not used. The first
    ``first_frames`` usable frames are all keyframes; after the first adjustment every ``stride``-th
    usable frame is. The reservoir holds at most ``max_keyframes``: when full, every other one is
    dropped and the stride doubles, so it keeps covering the whole track evenly (the poses of a hand
    that varies are what make its proportions observable). Every ``window`` new keyframes, one bundle
    adjustment over the whole reservoir refits the shape and the keyframes' poses, starting from the
    current shape and regularised by the model's prior only: each adjustment is a fresh estimate from all
    the evidence kept, so errors of earlier tracker poses do not accumulate (an estimate that chained
    each window's posterior into the next window's prior drifted away from the truth on the demo, the
    windows' poses being correlated through the tracker). ``observe`` returns a ``ShapeUpdate`` on
    the frames that end with an adjustment (the caller then moves the tracker to the update's pose and
    shape), else None; after ``max_windows`` adjustments the shape stays. ``size``: a known hand length
    (m) instead of the prior's median. Frames of several cameras follow ``views`` instead of the
    schedule the keyword arguments give, and estimate in every coordinate of ``model`` (one camera: in
    its learnt ones, ``ShapeModel.learnt``).
    """

    def __init__(self, model: ShapeModel, camera: Camera, *, first_frames: int = 4, window: int = 8,
                 stride: int = 3, max_keyframes: int = 24, min_visible: int = 15, size: float | None = None,
                 sigma_px: float | None = None, angle_sigma: float = 2.0, iterations: int = 5,
                 max_windows: int | None = 4, views: Schedule = VIEWS_SCHEDULE) -> None:
        mono = Schedule(first_frames, window, stride, max_keyframes, max_windows)  # checks them
        if size is not None and not size > 0:
            raise ValueError(f"size must be a positive hand length (m), got {size}")
        self.model = model
        self.camera = camera
        self.first_frames = first_frames
        self.window = window
        self.stride = stride
        self.max_keyframes = max_keyframes
        self.min_visible = min_visible
        self.size = size
        self.sigma_px = sigma_px
        self.angle_sigma = angle_sigma
        self.iterations = iterations
        self.max_windows = max_windows
        self.views = views
        self._schedules = (mono, views)
        self._learnt = model.learnt()
        self.reset()

    def reset(self) -> None:
        """Back to the prior: no frames seen."""
        # The learnt components alone until frames of several cameras come (``_widen``): one camera's keypoints
        # barely see the residual's directions (with them, the training subjects' one-camera error rose 1-2 %:
        # they took up noise; docs/SHAPE.md).
        self._model = self._learnt
        c = self._model.prior_mean()
        if self.size is not None:
            c[0] = np.log(self.size)
        self.coordinates_ = c
        k = self._model.n_coordinates - 1
        self.information_ = np.zeros((k, k))
        self.shape_ = self._model.shape(self.coordinates_)
        self.frames_ = 0
        self.windows_ = 0
        self._keys: list[list[np.ndarray]] = []
        self._new = 0
        self._seen = 0
        self._stride = 1
        self._cameras: tuple[RigCamera, ...] = ()

    def _widen(self) -> None:
        """From the learnt components to every direction of ``model``, keeping the estimate: the learnt
        components are the completed model's first ones, so the residual's coordinates start at 0 (its
        prior mean) and the shape is the same."""
        extra = self.model.n_coordinates - self._model.n_coordinates
        self._model = self.model
        self.coordinates_ = np.concatenate([self.coordinates_, np.zeros(extra)])
        self.information_ = np.pad(self.information_, (0, extra))

    @property
    def shape(self) -> HandShape:
        return self.shape_

    def settings(self) -> dict[str, object]:
        return {"first_frames": self.first_frames, "window": self.window, "stride": self.stride,
                "max_keyframes": self.max_keyframes, "min_visible": self.min_visible, "size": self.size,
                "sigma_px": self.sigma_px, "angle_sigma": self.angle_sigma, "iterations": self.iterations,
                "max_windows": self.max_windows, "views": dataclasses.asdict(self.views)}

    def discard(self) -> None:
        """Forget the keyframes added since the last adjustment (their poses belong to a lost track)."""
        if self._new:
            del self._keys[-self._new:]
        self._new = 0

    def observe(self, pose: np.ndarray, observation: Observation) -> ShapeUpdate | None:
        limit = self._schedules[bool(self._cameras)].max_windows
        if limit is not None and self.windows_ >= limit:
            return None
        if observation.views:
            return self._observe_views(pose, observation)
        if observation.n_visible < self.min_visible:
            return None
        return self._keyframe([np.asarray(pose, dtype=float).copy(), observation.keypoints, observation.confidence],
                              self.camera)

    def _observe_views(self, pose: np.ndarray, observation: Observation) -> ShapeUpdate | None:
        """``observe`` of a frame of several cameras: its keypoints in every view, and the size estimated.

        The reservoir holds one rig's frames: a frame of other cameras than the kept ones starts it afresh."""
        cameras = tuple(view_cameras(self.camera, observation))
        if cameras != self._cameras:
            if self._model is not self.model:
                self._widen()
            self._keys, self._new, self._cameras = [], 0, cameras
        if sum(view.n_visible for view in observation.all_views) < self.min_visible:
            return None
        views = observation.all_views
        return self._keyframe([np.asarray(pose, dtype=float).copy(), np.stack([v.keypoints for v in views]),
                               np.stack([v.confidence for v in views])], list(cameras))

    def _keyframe(self, key: list[np.ndarray], camera: Camera | list[RigCamera]) -> ShapeUpdate | None:
        """Add the frame ``key`` (pose, keypoints, confidences) when it is a keyframe, and adjust when a window is full."""
        several = not isinstance(camera, Camera)
        schedule = self._schedules[several]
        self._seen += 1
        if self._seen % self._stride:
            return None
        self._keys.append(key)
        self._new += 1
        if len(self._keys) > schedule.max_keyframes:
            self._keys = self._keys[len(self._keys) % 2::2]  # thin, keeping the newest
            self._stride *= 2
            self._seen = 0
        if self._new < (schedule.first_frames if self.windows_ == 0 else schedule.window):
            return None
        poses = np.array([key[0] for key in self._keys])
        kp = np.array([key[1] for key in self._keys])
        conf = np.array([key[2] for key in self._keys])
        k = self._model.n_coordinates - 1
        prior_info = np.diag(self._model.prior_precision()[1:])
        result = bundle_adjust(poses, kp, conf, camera, self._model, self.coordinates_, np.zeros(k), prior_info,
                               sigma_px=self.sigma_px, angle_sigma=self.angle_sigma, iterations=self.iterations,
                               estimate_size=several and self.size is None)
        vis = conf > 0
        if several:
            cameras, kp_all, conf_all = _rig_of(camera, kp, conf, len(poses))
            start_px = float(np.linalg.norm(_view_pixels(poses, cameras, self.shape_) - kp_all, axis=-1)[conf_all > 0].mean())
        else:
            start_px = float(np.linalg.norm(project_keypoints(poses, self.camera, self.shape_) - kp, axis=-1)[vis].mean())
        if self.windows_ == 0:
            self._stride = schedule.stride
            self._seen = 0
        self._new = 0
        if not result.cost < result.start_cost:
            return None  # nothing better: keep the shape
        for key, refined in zip(self._keys, result.poses, strict=True):
            key[0] = refined
        self.windows_ += 1
        self.frames_ = len(self._keys)
        self.information_ = result.information
        self.coordinates_ = result.coordinates
        self.shape_ = result.shape
        post = np.linalg.inv(prior_info + self.information_)
        ratio = np.sqrt(np.diag(post) * self._model.prior_precision()[1:])
        return ShapeUpdate(shape=result.shape, coordinates=result.coordinates.copy(), pose=result.poses[-1].copy(),
                           frames=self.frames_, window=poses.shape[0], pixel_error=result.pixel_error,
                           start_pixel_error=start_px, posterior_std_ratio=ratio,
                           size_observed=several and self.size is None)


__all__ = ["VIEWS_SCHEDULE", "BundleResult", "Schedule", "ShapeEstimator", "ShapeUpdate", "bundle_adjust"]
