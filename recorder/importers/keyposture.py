"""Key postures of a grasp (start of the approach, widest aperture, grasp closure) from 3D joints.

The thesis (4.1.3) aligns executions of one action at three key postures. For a recorded
grasp (approach, grasp, lift, as in DexYCB) they are found from the hand alone:

- **hand speed** ``v(t)``: speed in m/s of the centroid of the wrist and the four finger
  MCP joints (0, 5, 9, 13, 17), by central differences over the frame times (so dropped
  frames are handled), smoothed by a centred moving average of ``SPEED_WINDOW`` frames.
- **aperture** ``a(t)``: mean distance from the thumb tip (4) to the other four fingertips
  (8, 12, 16, 20), smoothed by a centred moving average of ``APERTURE_WINDOW`` frames.

Rule:

1. ``start`` = the first frame (the approach is under way when the recording begins).
2. The hand decelerates onto the object, stops while the fingers close, and accelerates
   again to lift it. The *grasp valley* is the most prominent local minimum of ``v``
   (``scipy.signal.find_peaks`` on ``-v``; prominence = how far the speed must rise on both
   sides before it can fall lower). The first and last frames cannot be valleys, so the
   final hold after the lift is never taken for the grasp.
3. ``end`` (grasp closure) = the first frame after the valley at which the speed has
   risen again by ``LIFT_FRACTION`` (15 %) of the way from the valley to the next speed
   peak: the lift has begun, so the grip is closed.
4. ``middle`` (widest aperture) = the frame of largest ``a`` in ``start .. end``.
5. ``rule`` records the branch: ``"valley"`` when the valley's prominence is at least
   ``MIN_PROMINENCE`` (0.10 m/s), ``"weak-valley"`` below that (a slow lift), and
   ``"fallback"`` when the speed has no local minimum of prominence ``WEAK_PROMINENCE``
   (0.01 m/s) at all; ``end`` is then the frame of least speed inside the middle 80 % of
   the sequence.

The constants were chosen on DexYCB subjects 01-07 (a first exploratory sweep also ran on
all subjects; the final choice was made on 01-07 alone) by comparing ``end`` with the frame
at which the grasped object has moved 10 mm (the object's pose is not used by the rule):
``end`` fell within 3 frames of it in 88.7 % of those 700 sequences (median -1 frame); on
subjects 08-10, 83.7 % (median 0). Of the 1000 sequences, 992 take the ``"valley"`` branch,
7 ``"weak-valley"``, 1 ``"fallback"``. Known failure: a hand that pauses mid-approach
before the real grasp can give the pause the more prominent valley (e.g. DexYCB sequence 261).

Always ``start <= middle <= end``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import find_peaks

from handreplay.tracking.alignment import DEFAULT_KEY_PHASES, frame_phases

SPEED_WINDOW = 5
APERTURE_WINDOW = 3
MIN_PROMINENCE = 0.1
WEAK_PROMINENCE = 0.01
LIFT_FRACTION = 0.15
_PALM_JOINTS = (0, 5, 9, 13, 17)
_FINGERTIPS = (8, 12, 16, 20)
_THUMB_TIP = 4


@dataclass(frozen=True)
class KeyPostures:
    """Frame indices of the three key postures and which branch of the rule found them."""

    start: int
    middle: int
    end: int
    rule: str
    """``"valley"``, ``"weak-valley"`` or ``"fallback"`` (module docstring, step 5)."""


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average; the window shrinks at the ends (no padding values invented)."""
    x = np.asarray(x, dtype=float)
    if window <= 1 or x.size == 0:
        return x.copy()
    half = window // 2
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(x.size)
    lo = np.maximum(idx - half, 0)
    hi = np.minimum(idx + half + 1, x.size)
    return (c[hi] - c[lo]) / (hi - lo)


def hand_speed(joints: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """Smoothed speed (m/s) of the palm centroid, shape (T,)."""
    centroid = joints[:, _PALM_JOINTS].mean(axis=1)
    if len(times_s) < 2:
        return np.zeros(len(times_s))
    velocity = np.gradient(centroid, times_s, axis=0)
    return moving_average(np.linalg.norm(velocity, axis=1), SPEED_WINDOW)


def aperture(joints: np.ndarray) -> np.ndarray:
    """Smoothed mean thumb-tip to fingertip distance (m), shape (T,)."""
    d = np.linalg.norm(joints[:, _FINGERTIPS] - joints[:, _THUMB_TIP, None], axis=-1).mean(axis=1)
    return moving_average(d, APERTURE_WINDOW)


def find_key_postures(joints: np.ndarray, times_s: np.ndarray) -> KeyPostures:
    """Apply the rule of the module docstring to one grasp: joints (T, 21, 3), times (T,) seconds."""
    joints = np.asarray(joints, dtype=float)
    times_s = np.asarray(times_s, dtype=float)
    T = joints.shape[0]
    if T == 0:
        raise ValueError("no frames")
    if T < 3:
        return KeyPostures(0, int(np.argmax(aperture(joints))), T - 1, "fallback")
    v = hand_speed(joints, times_s)
    valleys, props = find_peaks(-v, prominence=WEAK_PROMINENCE)
    if valleys.size:
        best = int(np.argmax(props["prominences"]))
        valley = int(valleys[best])
        peaks, _ = find_peaks(v)
        after = peaks[peaks > valley]
        peak = int(after[0]) if after.size else T - 1
        threshold = v[valley] + LIFT_FRACTION * (v[peak] - v[valley])
        end = valley + int(np.nonzero(v[valley : peak + 1] >= threshold)[0][0])
        rule = "valley" if props["prominences"][best] >= MIN_PROMINENCE else "weak-valley"
    else:
        lo, hi = int(0.1 * T), max(int(np.ceil(0.9 * T)), int(0.1 * T) + 1)
        end = lo + int(np.argmin(v[lo:hi]))
        rule = "fallback"
    middle = int(np.argmax(aperture(joints)[: end + 1]))
    return KeyPostures(0, middle, int(end), rule)


def grasp_phase(n_frames: int, key: KeyPostures) -> np.ndarray:
    """Phase of every frame: 0 at start, 0.5 at middle, 1 at end, 1 after end, NaN before start.

    ``tracking.alignment.frame_phases`` with the key postures as key frames, the inverse of
    the warp the priors' training aligns executions with. Where the middle coincides with the
    start, the phase there is 0.5 and runs 0.5 -> 1 to the end (training puts phases 0..0.5
    on that frame); where it coincides with the end, it runs 0 -> 0.5 and jumps to 1 at the end.
    """
    phase = frame_phases(n_frames, (key.start, key.middle, key.end), DEFAULT_KEY_PHASES)
    phase[np.arange(n_frames) < key.start] = np.nan
    return phase
