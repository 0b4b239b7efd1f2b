"""Import an STB sequence (Stereo Hand Pose Tracking Benchmark) as a free-motion recording.

Input: an ``.npz`` (or the folder holding exactly one) with ``joints`` (T, 21, 3) metres in
the left camera's frame, ``K_left`` (3, 3) and optionally ``image_size`` (width, height;
default 640 x 480). The keypoint order is ours **except joint 0, STB's palm centre**.

Joint 0. The wrist is not measured. Our hand model defines its palm centre as the midpoint
of the wrist and the centroid ``m`` of the four finger MCPs (5, 9, 13, 17); taking STB's
palm centre ``p`` to be that point gives the wrist ``w = 2 p - m``. The recording's
ground-truth joint 0 is this estimate (finite, as recordings require), and the model is
calibrated and fitted to the 21 joints with it (so the palm centre constrains the fit). The
stored ``fit_residual`` is over the 21 stored joints, as for every recording;
``info.generator`` adds the residual over the measured joints 1-20. On STB B1Counting
``|p - m|`` is a constant 33.5 mm (STB's palm is rigid), so the estimated wrist-to-MCP
distance is 67 mm; on the real frame-0 image (``BB_left_0.png``) the estimate projects
about 11 px (about 9 mm) from the wrist that MediaPipe finds there. ``p`` is recovered as the
midpoint of joint 0 and ``m``.

What the estimate is not. It is a construction of the importer, not a measurement, and the
recording says so (``info.wrist = WRIST_ESTIMATED``, schemas/TOPICS.md; ``info.extra["joint0"]``
keeps the note in words): evaluation scores joints 1-20 only and aligns the hands at their MCPs
(``formats.recording.wrist_is_measured``, docs/METRICS.md).

Handedness. The model is a right hand. ``--side auto`` (default) tests the joints'
chirality (``shared.handedness``, majority over frames) and mirrors ``x -> -x`` when they
are a left hand. STB B1Counting's joints are left-handed by that test in every frame,
although the data README speaks of a right hand: the right-hand model fits them mirrored
with 0.58 mm mean residual on joints 1-20, unmirrored with 5.9 mm; and MediaPipe, whose
labels assume a mirrored selfie image, calls the hand in BB_left_0.png "Right", i.e. a
left hand in an unmirrored image. ``info.extra`` records ``side`` and
``mirrored``; a mirrored recording's keypoints no longer match the dataset's images.

Every frame is labelled ``free`` with NaN phase, without executions. 2D keypoints are
simulated from the joints with ``K_left`` by the model of ``recorder.importers.shared``.

Stereo (``stereo=True``, ``recorder import stb --stereo``). STB's Bumblebee2 pair is rectified: one
set of intrinsics (``K_left``) for both cameras, the right camera ``baseline_m`` along the left
camera's x axis with the same orientation (the data's ``camera_params.json``, ``BB2Stereo``). The
recording then has two cameras (schemas/TOPICS.md "Cameras"): camera 0 the left one, as without
``--stereo``, camera 1 the right one at ``(baseline_m, 0, 0)`` in the rig frame, ``(-baseline_m, 0,
0)`` when the joints are mirrored (the mirror maps the whole scene, the cameras with it). Its
keypoints are simulated from the same joints by the same model, from a noise stream of its own;
both views are real geometry, the 2D detections of neither are real.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.npz import IMPORT_MEMBER_BYTES, NpzArchive
from handreplay.formats.recording import FREE_LABEL, HAND_SHAPE_TRUTH, WRIST_ESTIMATED, Recording, SequenceInfo, View
from handreplay.recorder.importers import shared
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import forward_kinematics
from handreplay.tracking.ik import valid_frames
from handreplay.tracking.rig import RigCamera

JOINT0_NOTE = "wrist estimated as 2 * STB palm centre - mean(MCP 5, 9, 13, 17); not measured: not scored"


@dataclass
class StbSequence:
    path: Path
    joints: np.ndarray
    camera: Camera
    baseline_m: float | None = None
    """The stereo baseline (m) where the file has ``baseline_m``."""


@dataclass(frozen=True)
class StbImportOptions:
    noise_px: float = 0.0
    seed: int = 0
    fps: float = 30.0
    side: str = "auto"
    subject: str = "stb"
    source: str = "stb"
    camera: Camera | None = field(default=None)
    """Override of the file's K_left / image_size (None: use the file's)."""
    stereo: bool = False
    """Both cameras of the pair (module docstring); needs the file's ``baseline_m``."""


def check_options(options: StbImportOptions) -> None:
    """InputError for a bad fps, noise or seed, before any work."""
    shared.check_fps(options.fps)
    shared.check_noise(options.noise_px)
    shared.check_seed(options.seed)


def load_stb(path: str | Path) -> StbSequence:
    """Load and check an STB npz (module docstring)."""
    npz = shared.find_npz(path)
    shared.check_npz(npz)
    try:
        with NpzArchive(npz, what=".npz file", max_member_bytes=IMPORT_MEMBER_BYTES,
                        max_total_bytes=2 * IMPORT_MEMBER_BYTES) as data:  # nothing unchecked is inflated
            missing = [k for k in ("joints", "K_left") if k not in data.files]
            if missing:
                raise InputError(f"npz lacks array(s) {', '.join(missing)} (an STB sequence needs joints and K_left)", npz)
            joints, K = data["joints"], data["K_left"]
            size = data["image_size"] if "image_size" in data.files else np.array([640, 480])
            raw_baseline = data["baseline_m"] if "baseline_m" in data.files else None
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise InputError(f"not a readable .npz file ({error})", npz) from None
    if joints.ndim != 3 or joints.shape[1:] != (21, 3) or not np.issubdtype(joints.dtype, np.floating):
        raise InputError(f"joints must be a float array of shape (T, 21, 3), got {joints.dtype} {joints.shape}", npz)
    if joints.shape[0] == 0:
        raise InputError("joints has no frames", npz)
    bad = np.nonzero(~np.all(np.isfinite(joints), axis=(1, 2)))[0]
    if bad.size:
        raise InputError(f"joints has NaN or infinite values (first in frame {int(bad[0])})", npz)
    if K.shape != (3, 3) or not (np.issubdtype(K.dtype, np.integer) or np.issubdtype(K.dtype, np.floating)):
        raise InputError(f"K_left must be a 3 x 3 numeric intrinsic matrix, got {K.dtype} {K.shape}", npz)
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[2, 2] != 1 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"K_left must be a finite 3 x 3 intrinsic matrix with K[2,2] = 1, got {K.tolist()}", npz)
    if (K[0, 1], K[1, 0], K[2, 0], K[2, 1]) != (0.0, 0.0, 0.0, 0.0):
        # a recording's camera is a pinhole without skew: dropping these would misplace every keypoint silently
        raise InputError(f"K_left must be of the pinhole form [fx 0 cx; 0 fy cy; 0 0 1] (no skew), got {K.tolist()}",
                         npz)
    size = np.asarray(size)
    if size.shape != (2,) or not np.issubdtype(size.dtype, np.integer) or np.any(size <= 0):
        raise InputError(f"image_size must be two positive integers (width, height), got {size.dtype} {size.shape}"
                         f"{' ' + str(size.tolist()) if size.size <= 4 else ''}", npz)
    baseline: float | None = None
    if raw_baseline is not None:
        value = np.asarray(raw_baseline)
        if value.shape != () or not np.issubdtype(value.dtype, np.floating) or not 0 < float(value) < 10:
            raise InputError(f"baseline_m must be one number of metres in (0, 10), got {value.dtype} {value.shape}"
                             f"{' ' + str(value.tolist()) if value.size <= 4 else ''}", npz)
        baseline = float(value)
    degenerate = np.flatnonzero(~valid_frames(estimate_wrist(joints)))
    if degenerate.size:
        raise InputError(f"joints are degenerate (coincident points, e.g. all zeros) in {degenerate.size} frame(s), "
                         f"first in frame {int(degenerate[0])}", npz)
    return StbSequence(npz, joints.astype(np.float64), Camera.from_K(K, int(size[0]), int(size[1])), baseline)


def estimate_wrist(joints: np.ndarray) -> np.ndarray:
    """Joints with joint 0 (STB palm centre p) replaced by the wrist ``2 p - m`` (module docstring)."""
    from handreplay.tracking.ik import wrist_from_palm_centre

    return wrist_from_palm_centre(joints)


def stb_recording(seq: StbSequence, options: StbImportOptions) -> Recording:
    """The free-motion recording of an STB sequence (module docstring)."""
    if options.side not in ("auto", "right", "left"):
        raise InputError(f"--side must be auto, right or left, got {options.side!r}")
    check_options(options)
    if options.stereo and seq.baseline_m is None:
        raise InputError("npz lacks baseline_m: a stereo import needs the pair's baseline", seq.path)
    joints = estimate_wrist(seq.joints)
    votes = shared.handedness(joints)
    right_fraction = float(np.mean(votes > 0))
    side = options.side if options.side != "auto" else ("right" if right_fraction >= 0.5 else "left")
    mirrored = side == "left"
    if mirrored:
        joints = shared.mirror_x(joints)
    camera = options.camera or seq.camera
    fit = shared.fit_sequence(joints)
    measured = np.linalg.norm(forward_kinematics(fit.poses, fit.shape)[:, 1:] - joints[:, 1:], axis=-1).mean(axis=1)
    T = joints.shape[0]
    timestamps_ns = shared.frame_timestamps(T, options.fps)
    info = SequenceInfo(
        subject=options.subject,
        source=options.source,
        fps=float(options.fps),
        hand_shape=HAND_SHAPE_TRUTH,
        wrist=WRIST_ESTIMATED,
        generator={
            "importer": "recorder import stb",
            "file": seq.path.name,
            "camera": camera.to_dict(),
            "noise_px": options.noise_px,
            "seed": options.seed,
            "confidence_model": shared.CONFIDENCE_MODEL,
            "joint0": JOINT0_NOTE,
            "side": side,
            "side_option": options.side,
            "right_handed_frames": right_fraction,
            "mirrored": mirrored,
            "fit_residual": "mean over the 21 stored joints (joint 0 = the estimated wrist)",
            "fit_residual_joints_1_20_mean_m": float(measured.mean()),
            "fit_residual_joints_1_20_p95_m": float(np.percentile(measured, 95)),
        },
        extra={
            "joint0": JOINT0_NOTE,
            "side": side,
            "mirrored": "true" if mirrored else "false",
            "file": seq.path.name,
        },
    )
    views = []
    if options.stereo:
        assert seq.baseline_m is not None
        right = RigCamera(camera, position=(-seq.baseline_m if mirrored else seq.baseline_m, 0.0, 0.0))
        keypoints = shared.simulate_keypoints(right.to_camera(joints), camera, options.noise_px,
                                              np.random.default_rng([int(options.seed), 0, 1]))
        views.append(View(right, keypoints, timestamps_ns.copy()))
        info.generator.update({"cameras": 2, "baseline_m": seq.baseline_m, "camera_1": "right, K_left, rectified"})
        info.extra["cameras"] = "0 left, 1 right"
    return Recording(
        views=views,
        keypoints=shared.simulate_keypoints(joints, camera, options.noise_px, shared.sequence_rng(options.seed, 0)),
        timestamps_ns=timestamps_ns,
        camera=camera,
        shape=fit.shape,
        poses=fit.poses,
        joints=joints,
        labels=[FREE_LABEL] * T,
        phase=np.full(T, np.nan),
        fit_residual=fit.residual,
        info=info,
    )
