"""A tracker driven with an estimated hand shape and lost-track recovery (any tracker of ``trackers``).

``Supervisor`` wraps a tracker (``tracker.Tracker``, with the ``relocate(pose, shape)`` hook of
``LMTracker`` and ``ParticleFilter``) and, per frame:

0. gates the keypoints against the last estimate (``tracking.outliers.KeypointGate``): each
   keypoint's confidence is scaled by the probability that it is no outlier; the tracker and the
   shape estimator see the gated keypoints, the recovery the raw ones; each camera of a rig has a
   gate of its own, judging its keypoints against the estimate projected into it;
1. applies a pending shape update: the tracker continues from the bundle adjustment's pose of the
   last frame under the new shape (``tracker.relocate``), so that the frame it now tracks is seen
   with the new shape;
2. steps the tracker;
3. asks the ``TrackRecovery`` monitor whether the estimate is a lost track (and with which pose to
   continue instead: ``tracking.track_recovery``, on camera 0's keypoints; with several cameras a
   recovery is kept only where its pose explains every view better than the estimate); a recovery
   relocates the tracker at once, replaces this frame's estimate by the recovered pose and discards
   the shape estimator's frames of the lost track;
4. gives the (possibly recovered) estimate to the ``ShapeEstimator`` (``tracking.shape_fit``),
   whose update, if any, waits for the next frame.

The gate (0.) and the recovery (3.) judge the estimate as the tracker's ``supervised(estimate)`` gives it,
where it has one: ``LMTracker`` with priors and ``LMSettings.supervise = "fit"`` gives its free fit, which its
track continues from while its estimate is that fit under the learnt prior (a recovery relocates the track,
and the prior's estimate can look right while the fit stays in a wrong basin); by default, the estimate.

Every frame on which the shape changes (the first, and each update) carries a ``ShapeChange`` in its
estimate; every frame with a recovery a ``Recovery`` (``tracker.Estimate``). The shape in use
before any update is the estimator's starting shape (the shape model's mean), or the given one.
"""

from __future__ import annotations

import copy
import dataclasses
import time

import numpy as np

from handreplay.tracking.catalogue import SHAPE_SOURCES
from handreplay.tracking.finger_prior import FingerPrior
from handreplay.tracking.hand_model import HandShape, forward_kinematics
from handreplay.tracking.outliers import KeypointGate
from handreplay.tracking.shape_fit import ShapeEstimator, ShapeUpdate
from handreplay.tracking.shape_model import ShapeModel
from handreplay.tracking.track_recovery import TrackRecovery
from handreplay.tracking.tracker import Estimate, Observation, Recovery, RelocatableTracker, ShapeChange
from handreplay.tracking.views import views_cost


class Supervisor:
    """Drive ``tracker`` with shape estimation (``estimator``), recovery (``recovery``) and outlier gating
    (``gate``); any may be None."""

    def __init__(self, tracker: RelocatableTracker, *, source: str, estimator: ShapeEstimator | None = None,
                 recovery: TrackRecovery | None = None, gate: KeypointGate | None = None, views: int = 1) -> None:
        if source not in SHAPE_SOURCES:
            raise ValueError(f"shape source must be one of {', '.join(SHAPE_SOURCES)}, got {source!r}")
        if (source == "estimate") != (estimator is not None):
            raise ValueError("a shape estimator is needed exactly when the shape source is 'estimate'")
        self.tracker = tracker
        self.source = source
        self.estimator = estimator
        self.recovery = recovery
        self.gate = gate
        if views < 1:
            raise ValueError(f"a tracker fuses at least one camera, got {views}")
        self.views = views
        """Cameras the tracker fuses (each frame's observation holds ``views - 1`` further views)."""
        self._view_gates = [copy.deepcopy(gate) for _ in range(views - 1)] if gate is not None else []
        """One outlier process per further camera: each view's detector errs on its own."""
        self._predicted: np.ndarray | None = None
        self._predicted_views: tuple[np.ndarray, ...] = ()
        self.name = tracker.name
        self.model_names = tracker.model_names
        self._pending: ShapeUpdate | None = None
        self.seconds = {"tracker": 0.0, "shape": 0.0, "recovery": 0.0}
        """Time spent in the tracker, the shape estimation and the recovery checks (cost accounting;
        never part of any output)."""

    @property
    def shape(self) -> HandShape:
        return self.tracker.shape

    def settings(self) -> dict[str, object]:
        out = dict(self.tracker.settings())
        out["shape"] = {"source": self.source, **({"estimator": self.estimator.settings()} if self.estimator else {})}
        out["recovery"] = self.recovery.settings() if self.recovery is not None else None
        if self.gate is not None:  # absent rather than None: runs without a gate keep their run ids
            out["outliers"] = self.gate.settings()
        if self.views > 1:  # likewise: one-camera runs keep their run ids
            out["views"] = self.views
        return out

    def start(self, observation: Observation) -> Estimate:
        self._pending = None
        self.seconds = dict.fromkeys(self.seconds, 0.0)
        if self.estimator is not None:
            self.estimator.reset()
            self.tracker.shape = self.estimator.shape
        t0 = time.perf_counter()
        estimate = self.tracker.start(observation)
        self.seconds["tracker"] += time.perf_counter() - t0
        judged = self._supervised(estimate)
        if self.recovery is not None:
            self.recovery.reset(observation, judged)
        self._reset_gates()
        self._predict(judged, observation)
        change = ShapeChange(shape=self.shape, source=self.source,
                             coordinates=None if self.estimator is None else self.estimator.coordinates_.copy())
        estimate = dataclasses.replace(estimate, shape_change=change)
        self._observe_shape(estimate, observation)
        return estimate

    def step(self, observation: Observation) -> Estimate:
        change = None
        if self._pending is not None:
            update, self._pending = self._pending, None
            self.tracker.relocate(update.pose, update.shape)
            change = ShapeChange(shape=update.shape, source=self.source, coordinates=update.coordinates.copy(),
                                 frames=update.frames, pixel_error=update.pixel_error,
                                 start_pixel_error=update.start_pixel_error,
                                 posterior_std_ratio=update.posterior_std_ratio.copy())
        t0 = time.perf_counter()
        seen = observation
        if self.gate is not None and self._predicted is not None:
            seen = self.gate.gate(observation, self._predicted)
            if observation.views:
                seen = self._gate_views(seen)
        estimate = self.tracker.step(seen)
        t1 = time.perf_counter()
        self.seconds["tracker"] += t1 - t0
        recovery = None
        judged = self._supervised(estimate)
        if self.recovery is not None:
            recovery = self.recovery.check(observation, judged, self.tracker, self.shape)
            if recovery is not None and observation.views:
                recovery = self._checked_in_every_view(recovery, judged, observation)
            self.seconds["recovery"] += time.perf_counter() - t1
            if recovery is not None:
                self.tracker.relocate(recovery.pose)
                joints = forward_kinematics(recovery.pose, self.shape)
                # The filter's step of this frame ends its segment (the next one restarts at the recovered
                # pose): its posterior is the recovered pose, so that a smoother gives this frame as reported.
                step = estimate.prior_step
                if step is not None:
                    step = dataclasses.replace(step, pose=recovery.pose.copy())
                estimate = dataclasses.replace(estimate, pose=recovery.pose.copy(), joints=joints,
                                               keypoints=self._project(joints), prior_step=step)
                if self.estimator is not None:
                    self.estimator.discard()
                self._reset_gates()
        if change is not None or recovery is not None or estimate.shape_change is not None \
                or estimate.recovery is not None:  # most frames have neither: no copy (a tenth of this step's own cost)
            estimate = dataclasses.replace(estimate, shape_change=change, recovery=recovery)
        self._predict(judged if recovery is None else estimate, observation)
        self._observe_shape(estimate, seen)
        return estimate

    def _checked_in_every_view(self, recovery: Recovery, estimate: Estimate, observation: Observation
                               ) -> Recovery | None:
        """The recovery (judged on camera 0's keypoints, ``TrackRecovery``) when its pose explains every view better
        than the estimate does, else None: camera 0 alone takes a hand it barely sees for a lost track (DexYCB's
        first frames) and would replace a fused estimate by a worse one."""
        camera = self.tracker.camera
        if views_cost(recovery.pose, observation, camera, self.shape) < views_cost(estimate.pose, observation, camera,
                                                                                    self.shape):
            return recovery
        return None

    def _supervised(self, estimate: Estimate) -> Estimate:
        """What the gates and the recovery judge of ``estimate``: the tracker's ``supervised(estimate)`` where it
        has one (``LMTracker`` with ``supervise="fit"``: its free fit), else the estimate itself."""
        supervised = getattr(self.tracker, "supervised", None)
        return estimate if supervised is None else supervised(estimate)

    def _reset_gates(self) -> None:
        for gate in ([self.gate] if self.gate is not None else []) + self._view_gates:
            gate.reset()

    def _predict(self, estimate: Estimate, observation: Observation) -> None:
        """What the gates judge the next frame against: the (supervised) estimate's keypoints in every camera."""
        self._predicted = estimate.keypoints
        if observation.views:
            self._predicted_views = tuple(view.camera.project(estimate.joints) for view in observation.views
                                          if view.camera is not None)

    def _gate_views(self, seen: Observation) -> Observation:
        """``seen`` (camera 0 gated) with every further view gated by its own outlier process."""
        if len(seen.views) != len(self._view_gates) or len(self._predicted_views) != len(seen.views):
            raise ValueError(f"the supervisor fuses {self.views} cameras, the frame has {1 + len(seen.views)}")
        for gate, view in zip(self._view_gates, seen.views):
            if view.camera is not None:  # the outlier's uniform density is over this camera's own image
                gate.area = float(view.camera.camera.width * view.camera.camera.height)
        views = tuple(gate.gate(view, predicted)
                      for gate, view, predicted in zip(self._view_gates, seen.views, self._predicted_views))
        return seen.with_views(views)

    def _project(self, joints: np.ndarray) -> np.ndarray:
        return self.tracker.camera.project(joints)

    def _observe_shape(self, estimate: Estimate, observation: Observation) -> None:
        if self.estimator is not None:
            t0 = time.perf_counter()
            self._pending = self.estimator.observe(estimate.pose, observation)
            self.seconds["shape"] += time.perf_counter() - t0




def supervise(tracker: RelocatableTracker, *, source: str, model: ShapeModel | None = None,
              hand_length: float | None = None, recovery: bool = True,
              finger_prior: FingerPrior | None = None, outliers: bool = True, views: int = 1) -> Supervisor:
    """``tracker`` driven as ``replay run`` drives it: the shape from ``source`` and lost-track recovery.

    ``source="estimate"`` needs the shape ``model``; the tracker starts with the model's mean
    proportions at ``hand_length`` (m) when the user knows it, else at the prior's median size.
    The other sources keep the tracker's own shape (set by whoever made it). ``finger_prior`` lets the
    recovery test implausible finger postures; ``outliers`` gates each frame's keypoints against the
    last estimate (``tracking.outliers``), each of the ``views`` cameras with an outlier process of its own.
    """
    estimator = None
    if source == "estimate":
        if model is None:
            raise ValueError("estimating the shape needs a shape model")
        estimator = ShapeEstimator(model, tracker.camera, size=hand_length)
        tracker.shape = estimator.shape
    elif hand_length is not None:
        raise ValueError("a hand length is only used when the shape is estimated")
    camera = tracker.camera
    return Supervisor(tracker, source=source, estimator=estimator,
                      recovery=TrackRecovery(camera, finger_prior=finger_prior) if recovery else None,
                      gate=KeypointGate(float(camera.width * camera.height)) if outliers else None, views=views)


__all__ = ["SHAPE_SOURCES", "Supervisor", "supervise"]
