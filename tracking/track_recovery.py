"""Lost-track detection and recovery: a track that fits the keypoints with a wrong 3D pose.

Why tracks get lost (measured on DexYCB subjects 01-07, lm-free with the true shape, started as
``replay run`` starts, on the first frame showing 4 keypoints): the hand enters the image, the
tracker starts from the 4-7 keypoints it sees, and ``keypoint_fit.initial_pose`` picks one of the
many poses that explain them, often with the palm the wrong way round. When the whole hand comes
into view that pose is a local minimum the frame-to-frame fit never leaves: the fingers bend to
fit the flipped palm's projection at a 2D error of 3-7 px (1-1.5 px on good frames at 1 px of
keypoint noise) and a 3D error of 100-200 mm. 9 of the 175 training sequences were lost that way
for 10 frames or more (every lost frame had started from fewer than 15 keypoints) and many more
for a few frames.

``TrackRecovery.check`` runs after every tracker step and tests other explanations of the current
frame when one of three cheap signals says the track may be wrong:

- ``coverage``: the track started (or was last tested) from fewer than ``full_keypoints`` (15)
  keypoints and the frame now shows at least that many, and once more when it first shows all 21:
  the start was under-determined, and now it need not be (15 keypoints can still leave the palm's
  side open; on one DexYCB test sequence only the frame with 21 settled it);
- ``residual``: the persistent pixel error exceeds ``residual_factor`` times its median over the
  track's last ``baseline_frames`` healthy frames (and ``residual_floor_px``) on ``patience``
  consecutive frames: a sudden rise of the 2D residual. The persistent error is the mean over the
  visible keypoints of each one's smaller error on this frame and the last (``persistent_residual``):
  a lost pose misses the same keypoints frame after frame, a detector's outlier (a keypoint on the
  wrong finger for a frame) rarely strikes the same keypoint twice running, and one outlier of 50 px
  among 21 keypoints would otherwise raise the mean error by 2.4 px, a lost track's rise;
- ``implausible`` (with a ``FingerPrior``): a finger's posture has been doubted for ``patience`` frames:
  one that a healthy hand does not take (``tracking.finger_anatomy``: a hyperextended MCP with a PIP flexed
  past 60 degrees, say, which fits the keypoints as well as the true posture; a finger bent backwards; a
  thumb adducted into the palm), or one beyond the grasp Gaussian's 0.999 quantile while the grasps explain
  the hand: while at most ``aside_share`` (a quarter) of the last ``aside_frames`` (30) frames had a finger
  beyond it. On grasps a finger beyond it is rare and is how a track goes wrong (seen on the demo: thumbs
  extended backwards, 40-70 mm from the truth and within a pixel of the keypoints); on free motion it is most frames
  and says nothing (STB counting: 90 % of the true postures), so there the prior steps aside. Until issue 21
  the grasp test judged every frame (``implausible="prior"``), and the refits it caused on free motion
  replaced valid postures (below); ``implausible="anatomy"`` is the anatomical test alone.

The hypotheses: for ``coverage`` and ``residual`` a re-initialisation from the frame alone
(``keypoint_fit.initial_pose``: 16 palm orientations, palm towards and away from the camera, each fitted)
and, when fingers are in doubt, the track with those fingers restarted from their mean posture and
refitted (``keypoint_fit.fit_keypoints``, a single start: cheap). The best by robust keypoint cost
(``keypoint_fit.log_likelihood``, negated) plus the fingers' penalties under the finger prior (its
mixture of the training postures' Gaussian and a broad component over the joint-limit box,
``FingerPrior.penalty``) replaces the track when its cost is below ``1 - margin`` times the track's, or,
with fingers in doubt, within ``1 + posture_margin`` of it and likelier: between explanations of the
same keypoints the prior decides. Otherwise the track stands. ``posture_margin`` is 0: a refitted
posture must fit the keypoints at least as well. Measured on STB counting (real free motion, the
DexYCB-trained finger prior, lm-free, frames 0-299, where these were chosen): with the old 20 % and the
Gaussian alone the finger test replaced the track 40 times in 300 frames (9.45 mm wrist-aligned), often
by a grasp-like refit that fitted the keypoints worse; with both changes 19 times (8.94 mm), each a refit
whose keypoint cost is lower (lm-free's own fit had stopped short of it). Without the finger prior the
same frames cost 14.9 mm (a finger stuck in a wrong basin over frames 95-280). Issue 21 measured those
refits against the truth (all 1500 STB frames, no occlusion, the grasp quantile as the test): of lm-free's
90 refitted fingers 56 ended more than 2 mm further from the true finger than the track had it and 4
nearer; the lower keypoint cost was the 1 px noise fitted by a posture the track's continuity had ruled
out (lm-free 4.1 recoveries / 100 frames, lm 6.5, pf 7.5 and 6.8). The few that mattered were thumbs
flipped to the far side of their abduction (-50 against +50 degrees) and fingers bent backwards, which
the anatomical test keeps flagging. With ``aside`` (all 1500 STB frames, no occlusion, seeds 0 and 1) the
recoveries / 100 frames fall from 4.1 to 0.7 (lm-free), 6.5 to 1.3 (lm), 4.2 to 1.4 (pf-free) and 7.1 to 1.4
(pf), the wrist-aligned error from 5.7 to 5.0, 5.9 to 4.9, 8.4 to 4.5 and 5.6 to 4.6 mm, and no run loses
its track (2 of 8 did). The share that makes the prior step
aside was chosen on training data: 30-frame windows of the training frames' true postures have at most
a fifth of their frames beyond the quantile (179 of 181 training recordings; the others 0.43 and 0.6),
STB's frames 0-299 at least a third. Either way the signal
that fired is reset and ``cooldown`` frames pass before the next
test (frames in it do not enter the residual's baseline). Thresholds are relative to the track's own
residual, so they carry over between keypoint noise levels (synthetic, DexYCB, a detector); all were
chosen on DexYCB subjects 01-07 and the synthetic training subjects. """

from __future__ import annotations

from collections import deque

import numpy as np

from handreplay.tracking.camera import Camera
from handreplay.tracking.finger_anatomy import implausible_fingers
from handreplay.tracking.finger_prior import FingerPrior
from handreplay.tracking.hand_model import N_KEYPOINTS, HandShape, project_keypoints
from handreplay.tracking.keypoint_fit import (
    DEFAULT_SIGMA_PX,
    MIN_START_KEYPOINTS,
    fit_keypoints,
    initial_pose,
    log_likelihood,
)
from handreplay.tracking.tracker import Estimate, Observation, Recovery


def keypoint_errors(keypoints: np.ndarray, observation: Observation) -> np.ndarray:
    """Distance (px) (21,) between predicted keypoints (21, 2) and the observed ones; NaN where hidden."""
    d = np.linalg.norm(keypoints - observation.keypoints, axis=1)
    return np.where(observation.visible, d, np.nan)


def pixel_residual(keypoints: np.ndarray, observation: Observation) -> float:
    """Mean distance (px) between predicted keypoints (21, 2) and the visible observed ones (NaN if none)."""
    e = keypoint_errors(keypoints, observation)
    seen = e[np.isfinite(e)]
    return float(seen.mean()) if seen.size else float("nan")


def persistent_residual(errors: np.ndarray, previous: np.ndarray) -> float:
    """Mean over the visible keypoints of min(error now, error on the last frame) (px; NaN if none visible).

    ``errors`` and ``previous`` (21,) are ``keypoint_errors`` of two consecutive frames; a keypoint hidden
    on the last frame counts with its error now."""
    v = np.isfinite(errors)
    if not v.any():
        return float("nan")
    kept = np.where(np.isfinite(previous[v]), np.minimum(errors[v], previous[v]), errors[v])
    return float(kept.mean())


IMPLAUSIBLE_TESTS = ("aside", "anatomy", "prior")
"""Which finger postures the ``implausible`` signal doubts: ``anatomy``, those ``tracking.finger_anatomy`` finds
anatomically odd; ``prior``, those beyond the finger prior's training quantile (``FingerPrior.implausible``: the test
before issue 21); ``aside`` (the default), the anatomical ones always and the prior's while the grasps explain the hand:
while at most ``aside_share`` of the last ``aside_frames`` frames had a finger beyond the quantile."""


class TrackRecovery:
    """Detect a lost track and re-initialise it from the current frame (module docstring)."""

    def __init__(self, camera: Camera, *, sigma_px: float = DEFAULT_SIGMA_PX, full_keypoints: int = 15,
                 residual_factor: float = 2.5, residual_floor_px: float = 2.0,
                 patience: int = 2, baseline_frames: int = 30, margin: float = 0.2, cooldown: int = 2,
                 n_iter: int = 15, finger_prior: FingerPrior | None = None, posture_margin: float = 0.0,
                 implausible: str = "aside", aside_frames: int = 30, aside_share: float = 0.25) -> None:
        if not (full_keypoints >= MIN_START_KEYPOINTS and residual_factor > 1.0
                and residual_floor_px >= 0.0 and patience >= 1 and baseline_frames >= 1 and 0.0 <= margin < 1.0
                and cooldown >= 0 and n_iter >= 1 and -1.0 < posture_margin < 1.0 and implausible in IMPLAUSIBLE_TESTS
                and aside_frames >= 1 and 0.0 <= aside_share <= 1.0):
            raise ValueError("invalid recovery settings")
        self.camera = camera
        self.sigma_px = sigma_px
        self.full_keypoints = full_keypoints
        self.residual_factor = residual_factor
        self.residual_floor_px = residual_floor_px
        self.patience = patience
        self.baseline_frames = baseline_frames
        self.margin = margin
        self.cooldown = cooldown
        self.n_iter = n_iter
        self.finger_prior = finger_prior
        self.posture_margin = posture_margin
        self.implausible = implausible
        self.aside_frames = aside_frames
        self.aside_share = aside_share
        self._grasp_flags: deque[bool] = deque(maxlen=aside_frames)
        self._odd = 0
        self._errors = np.full(N_KEYPOINTS, np.nan)
        self._history: deque[float] = deque(maxlen=baseline_frames)
        self._n_ref = 0
        self._high = 0
        self._wait = 0
        self.attempts = 0
        """Re-initialisations tried (the expensive part), for cost accounting."""

    def settings(self) -> dict[str, object]:
        keys = ("sigma_px", "full_keypoints", "residual_factor", "residual_floor_px", "patience",
                "baseline_frames", "margin", "cooldown", "n_iter", "posture_margin")
        out: dict[str, object] = {k: getattr(self, k) for k in keys}
        prior: dict[str, object] | None = None if self.finger_prior is None else {
            "quantile": self.finger_prior.quantile, "frames": self.finger_prior.n_frames_,
            "broad_weight": self.finger_prior.broad_weight}
        if prior is not None and self.implausible != "prior":
            # only away from what the runs before the setting did (schemas/RUNS.md), so they keep their run ids
            prior["implausible"] = self.implausible
            if self.implausible == "aside":
                prior["aside_frames"], prior["aside_share"] = self.aside_frames, self.aside_share
        out["finger_prior"] = prior
        return out

    def reset(self, observation: Observation, estimate: Estimate) -> None:
        """A track starts (or restarts) from ``observation``."""
        self._history.clear()
        self._n_ref = observation.n_visible
        self._high = 0
        self._wait = 0
        self._odd = 0
        self._grasp_flags.clear()
        self.attempts = 0
        self._errors = keypoint_errors(estimate.keypoints, observation)
        self._record(pixel_residual(estimate.keypoints, observation))

    def _record(self, px: float) -> None:
        if np.isfinite(px):
            self._history.append(px)

    def _signal(self, observation: Observation, px: float) -> str | None:
        n = observation.n_visible
        if n < MIN_START_KEYPOINTS:
            # The hand has left the view: it comes back as under-determined as it first came in.
            self._n_ref = min(self._n_ref, n)
            return None
        # Each level once: a start from fewer keypoints, tested again when the whole hand shows (15 keypoints
        # can still leave the palm's side open; 21 rarely do).
        if any(self._n_ref < level <= n for level in (self.full_keypoints, N_KEYPOINTS)):
            return "coverage"
        # The floor first: most frames are below it, and the median is the per-frame cost of this check.
        if self._history and np.isfinite(px) and px > self.residual_floor_px:
            baseline = float(np.median(self._history))
            if px > self.residual_factor * baseline:
                self._high += 1
                # the persistent error is high only from the second frame a pose misses the same keypoints,
                # so it counts the first of the ``patience`` frames already
                return "residual" if self._high >= max(1, self.patience - 1) else None
        self._high = 0
        return None

    def _doubted(self, angles: np.ndarray) -> np.ndarray:
        """(5,) bool: the fingers of ``angles`` (20,) the ``implausible`` signal doubts on this frame (``implausible``)."""
        assert self.finger_prior is not None
        grasp = self.finger_prior.implausible(angles)
        if self.implausible == "prior":
            return grasp
        anatomy = implausible_fingers(angles)
        if self.implausible == "anatomy":
            return anatomy
        # The grasp prior judges a finger only while it explains the hand: on grasps a finger beyond its quantile
        # is rare (1 training frame in 1000 a finger), on free motion it is most frames (STB counting: 90 %).
        self._grasp_flags.append(bool(grasp.any()))
        explained = sum(self._grasp_flags) <= self.aside_share * len(self._grasp_flags)
        return anatomy | grasp if explained else anatomy

    def _score(self, pose: np.ndarray, keypoints: np.ndarray, observation: Observation) -> tuple[float, float]:
        """(robust keypoint cost, cost plus 1/2 the fingers' squared Mahalanobis distances under the prior)."""
        cost = -float(log_likelihood(keypoints, observation, self.sigma_px))
        if self.finger_prior is None:
            return cost, cost
        return cost, cost + float(self.finger_prior.penalty(pose[7:]).sum())

    def check(self, observation: Observation, estimate: Estimate, tracker: object, shape: HandShape) -> Recovery | None:
        """After a tracker step: None if the track stands, else the ``Recovery`` to continue from."""
        errors = keypoint_errors(estimate.keypoints, observation)
        px = persistent_residual(errors, self._errors)
        self._errors = errors
        flagged = np.zeros(5, dtype=bool)
        if self.finger_prior is not None and observation.n_visible >= MIN_START_KEYPOINTS:
            flagged = self._doubted(np.asarray(estimate.pose, dtype=float)[7:])
        self._odd = self._odd + 1 if flagged.any() else 0
        if self._wait > 0:
            # Right after a test that kept the track: a frame suspected of being off is no baseline.
            self._wait -= 1
            return None
        reason = self._signal(observation, px)
        if reason is None and self._odd >= self.patience:
            reason = "implausible"
        if reason is None:
            if self._high == 0:
                self._record(px)
            return None
        self.attempts += 1
        self._wait = self.cooldown
        self._high = 0
        self._odd = 0
        if reason == "coverage":
            self._n_ref = observation.n_visible
        # Hypotheses: the frame alone (16 palm orientations), and with a finger prior the track with its
        # doubted fingers restarted from their mean posture.
        poses = []
        if reason != "implausible":  # the expensive one: for a track whose whole pose is in doubt
            poses.append(initial_pose(observation, self.camera, shape, sigma_px=self.sigma_px, n_iter=self.n_iter)[0])
        if flagged.any() and self.finger_prior is not None:  # only a finger prior flags fingers
            start = np.array(estimate.pose, dtype=float)
            idx = 7 + (4 * np.flatnonzero(flagged)[:, None] + np.arange(4)).ravel()
            start[idx] = self.finger_prior.mean_[idx - 7]
            poses.append(fit_keypoints(start, observation, self.camera, shape, sigma_px=self.sigma_px,
                                       n_iter=self.n_iter)[0][0])
        cost_now, score_now = self._score(np.asarray(estimate.pose, dtype=float), estimate.keypoints, observation)
        scored = [(self._score(p, project_keypoints(p, self.camera, shape), observation), i, p) for i, p in enumerate(poses)]
        (cost_new, score_new), _, pose = min(scored, key=lambda item: (item[0][1], item[1]))
        candidate = project_keypoints(pose, self.camera, shape)
        # A clearly better fit (by the margin), or, with fingers in doubt, an as good fit (within the margin)
        # of a likelier posture: the prior decides between explanations of the same keypoints.
        better = cost_new < (1.0 - self.margin) * cost_now or (
            flagged.any() and cost_new <= (1.0 + self.posture_margin) * cost_now and score_new < score_now)
        if not better:
            return None
        self._n_ref = max(self._n_ref, observation.n_visible)
        px_new = pixel_residual(candidate, observation)
        self._errors = keypoint_errors(candidate, observation)
        self._history.clear()
        self._record(px_new)
        return Recovery(reason=reason, pose=pose, previous_pose=np.asarray(estimate.pose, dtype=float).copy(),
                        cost_before=cost_now, cost_after=cost_new, pixel_error_before=px, pixel_error_after=px_new,
                        hypotheses=1 + len(poses))


__all__ = ["IMPLAUSIBLE_TESTS", "TrackRecovery", "keypoint_errors", "persistent_residual", "pixel_residual"]
