"""Grasp-like actions defined by three key postures (start, middle, end), thesis 4.1.3.

Each action is a reach-to-grasp: the hand starts relaxed (``start``), opens to its
widest preshape on the way to the object (``middle``, the aperture peak of a reach) and
closes on the object (``end``). Key postures hold the 20 finger angles of the pose
layout (docs/DESIGN.md): 4 per finger in the order thumb, index, middle, ring, little; per
finger ``[abduction, base flexion, middle flexion, distal flexion]`` (thumb: CMC
abduction, CMC flexion, MCP, IP). They are written below in degrees, per finger, and
stored in radians; positive flexion curls toward the palm.

Finger abduction is written as *spread*: degrees away from the middle finger (for the
middle finger itself, toward the index); ``_SPREAD_SIGN`` maps spread onto the hand
model's abduction sign. The thumb's first two angles are used as written.

Every key posture lies inside the hand model's joint limits (tested).

Subjects vary an action along four style synergies derived from its key postures
(``style_synergies``: curl, thumb opposition, spread, ulnar-radial progression); the
precision grasps name the keypoints their thumb tip touches (``Action.contact``) so the
generator can keep that contact for every subject's hand.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from handreplay.recorder.synth.catalogue import ACTION_DESCRIPTIONS
from handreplay.tracking.hand_model import N_FINGER_ANGLES, POSE_LOWER, POSE_UPPER

KEY_POSTURE_NAMES = ("start", "middle", "end")
"""Names of the three key postures of every action, in time order."""

KEY_PHASES = (0.0, 0.5, 1.0)
"""Phase of each key posture: the phase is piecewise linear in frames between them."""

# Sign that turns "spread away from the middle finger" into the model's abduction, per
# finger (thumb entry unused): the model's abduction is positive toward the thumb (+x).
_SPREAD_SIGN = np.array([1.0, 1.0, 1.0, -1.0, -1.0])

Finger = tuple[float, float, float, float]


@dataclass(frozen=True)
class Action:
    """A grasp-like action: name, what it grasps, and its key postures.

    Attributes:
        name: identifier used in labels and on the command line.
        description: the grasp and a typical object.
        key_postures: (3, 20) finger angles in radians at start, middle and end.
        grasp_rotvec: (3,) mean wrist orientation at the grasp (rotation vector, radians,
            hand-local -> camera, applied to the palm-facing-camera base orientation).
        contact: keypoints (21-point order) whose mean the thumb tip (keypoint 4) touches
            at the end posture; empty for grasps without a thumb contact. The generator
            keeps the thumb tip's offset from that point as defined here (``generator``).
    """

    name: str
    description: str
    key_postures: np.ndarray
    grasp_rotvec: np.ndarray
    contact: tuple[int, ...] = ()

    @property
    def start(self) -> np.ndarray:
        return self.key_postures[0]

    @property
    def middle(self) -> np.ndarray:
        return self.key_postures[1]

    @property
    def end(self) -> np.ndarray:
        return self.key_postures[2]


def _posture(
    thumb: Finger, index: Finger, middle: Finger, ring: Finger, little: Finger
) -> np.ndarray:
    """20 finger angles in radians from per-finger degrees (finger abduction as spread)."""
    fingers = np.array([thumb, index, middle, ring, little], dtype=float)
    fingers[1:, 0] *= _SPREAD_SIGN[1:]
    return np.deg2rad(fingers).reshape(N_FINGER_ANGLES)


# A relaxed, slightly curled hand: the start of every reach (each action varies it a little).
_RELAXED: dict[str, Finger] = {
    "thumb": (25.0, 10.0, 10.0, 10.0),
    "index": (8.0, 15.0, 20.0, 10.0),
    "middle": (0.0, 18.0, 25.0, 12.0),
    "ring": (6.0, 22.0, 30.0, 15.0),
    "little": (12.0, 25.0, 32.0, 15.0),
}


def _relaxed(**changes: Finger) -> np.ndarray:
    return _posture(**{**_RELAXED, **changes})


def _action(
    name: str,
    postures: Sequence[np.ndarray],
    grasp_deg: Sequence[float],
    contact: tuple[int, ...] = (),
) -> Action:
    keys = np.stack(postures)
    keys.setflags(write=False)
    rotvec = np.deg2rad(np.asarray(grasp_deg, dtype=float))
    rotvec.setflags(write=False)
    return Action(name, ACTION_DESCRIPTIONS[name], keys, rotvec, contact)


_ACTION_LIST = (
    _action(
        "power_cylinder",
        [
            _relaxed(),
            _posture(
                thumb=(50.0, 10.0, 0.0, 0.0),
                index=(8.0, 8.0, 12.0, 5.0),
                middle=(0.0, 8.0, 12.0, 5.0),
                ring=(8.0, 10.0, 15.0, 5.0),
                little=(14.0, 12.0, 15.0, 5.0),
            ),
            _posture(
                thumb=(40.0, 35.0, 25.0, 30.0),
                index=(0.0, 55.0, 75.0, 40.0),
                middle=(0.0, 58.0, 78.0, 42.0),
                ring=(0.0, 60.0, 80.0, 42.0),
                little=(3.0, 62.0, 80.0, 40.0),
            ),
        ],
        (0.0, -35.0, 10.0),
    ),
    _action(
        "precision_pinch",
        [
            _relaxed(),
            _posture(
                thumb=(40.0, 20.0, 5.0, 5.0),
                index=(4.0, 20.0, 20.0, 10.0),
                middle=(0.0, 25.0, 35.0, 20.0),
                ring=(6.0, 30.0, 45.0, 25.0),
                little=(10.0, 35.0, 50.0, 25.0),
            ),
            _posture(
                thumb=(30.0, 36.0, 21.0, 15.0),
                index=(0.0, 46.0, 52.0, 26.0),
                middle=(0.0, 45.0, 65.0, 35.0),
                ring=(3.0, 55.0, 80.0, 45.0),
                little=(6.0, 60.0, 85.0, 45.0),
            ),
        ],
        (20.0, 0.0, -15.0),
        contact=(8,),
    ),
    _action(
        "tripod",
        [
            _relaxed(),
            _posture(
                thumb=(45.0, 15.0, 5.0, 5.0),
                index=(6.0, 20.0, 20.0, 10.0),
                middle=(0.0, 20.0, 20.0, 10.0),
                ring=(6.0, 25.0, 40.0, 20.0),
                little=(10.0, 30.0, 45.0, 25.0),
            ),
            _posture(
                thumb=(31.0, 44.0, 22.0, 16.0),
                index=(-3.0, 53.0, 43.0, 17.0),
                middle=(3.0, 44.0, 58.0, 28.0),
                ring=(3.0, 55.0, 80.0, 40.0),
                little=(6.0, 60.0, 85.0, 45.0),
            ),
        ],
        (25.0, 10.0, 0.0),
        contact=(8, 12),
    ),
    _action(
        "lateral_key",
        [
            _relaxed(),
            _posture(
                thumb=(48.0, 0.0, 0.0, 0.0),
                index=(3.0, 45.0, 60.0, 30.0),
                middle=(0.0, 50.0, 70.0, 35.0),
                ring=(3.0, 55.0, 75.0, 40.0),
                little=(6.0, 60.0, 80.0, 40.0),
            ),
            _posture(
                thumb=(2.0, 23.0, 22.0, 24.0),
                index=(0.0, 55.0, 75.0, 40.0),
                middle=(0.0, 60.0, 85.0, 45.0),
                ring=(0.0, 65.0, 90.0, 45.0),
                little=(3.0, 70.0, 90.0, 45.0),
            ),
        ],
        (0.0, -45.0, -10.0),
        contact=(6, 7),
    ),
    _action(
        "spherical",
        [
            _relaxed(),
            _posture(
                thumb=(48.0, 15.0, 0.0, 0.0),
                index=(20.0, 5.0, 10.0, 5.0),
                middle=(3.0, 5.0, 10.0, 5.0),
                ring=(16.0, 5.0, 10.0, 5.0),
                little=(28.0, 8.0, 10.0, 5.0),
            ),
            _posture(
                thumb=(50.0, 30.0, 15.0, 15.0),
                index=(16.0, 35.0, 45.0, 25.0),
                middle=(2.0, 35.0, 45.0, 25.0),
                ring=(12.0, 38.0, 48.0, 25.0),
                little=(22.0, 40.0, 50.0, 25.0),
            ),
        ],
        (30.0, 0.0, 0.0),
    ),
    _action(
        "hook",
        [
            _relaxed(),
            _posture(
                thumb=(30.0, 5.0, 5.0, 5.0),
                index=(6.0, 5.0, 10.0, 5.0),
                middle=(0.0, 5.0, 10.0, 5.0),
                ring=(6.0, 5.0, 10.0, 5.0),
                little=(10.0, 5.0, 10.0, 5.0),
            ),
            _posture(
                thumb=(30.0, 10.0, 10.0, 10.0),
                index=(0.0, 15.0, 85.0, 50.0),
                middle=(0.0, 15.0, 88.0, 52.0),
                ring=(2.0, 18.0, 88.0, 52.0),
                little=(4.0, 20.0, 85.0, 50.0),
            ),
        ],
        (-20.0, 0.0, 0.0),
    ),
)

ACTIONS: dict[str, Action] = {action.name: action for action in _ACTION_LIST}
"""All actions by name, in the order of the table above (and of ``catalogue.ACTION_DESCRIPTIONS``)."""



def get_action(name: str) -> Action:
    """The action called ``name``; ``KeyError`` listing the known names otherwise."""
    try:
        return ACTIONS[name]
    except KeyError:
        raise KeyError(f"unknown action {name!r}; known: {', '.join(ACTIONS)}") from None


def finger_limits() -> tuple[np.ndarray, np.ndarray]:
    """(20,) lower and upper limits of the finger angles, from the hand model."""
    return np.asarray(POSE_LOWER[7:], dtype=float), np.asarray(POSE_UPPER[7:], dtype=float)


SYNERGY_NAMES = ("curl", "opposition", "spread", "progression")
"""The posture-style synergies of ``style_synergies``, in order."""

_KEY_WEIGHT = np.array([0.5, 1.0, 1.0])
"""Style moves the relaxed start posture half as much as the preshape and the grasp."""
_FLEX_WEIGHT = np.array([1.0, 1.0, 0.6])
"""Base, middle and distal flexion move together, the distal joint less (coupled tendons)."""
_SPREAD_WEIGHT = np.array([0.4, 1.0, 0.3, 0.8, 1.0])
"""Spread synergy per finger (thumb: CMC abduction)."""
_PROGRESSION = np.array([-1.0, -1.0 / 3.0, 1.0 / 3.0, 1.0])
"""Ulnar-radial progression: index to little finger."""


def style_synergies(action: Action) -> np.ndarray:
    """(4, 3, 20) the action's posture-style directions (``SYNERGY_NAMES``), max |entry| 1.

    Derived from the key postures, per key posture ``k`` (weight 0.5, 1, 1 for start,
    middle, end), for finger ``f`` and flexion joint ``j`` (weights 1, 1, 0.6):

    * ``curl``: every flexion moves by ``w_k w_j (0.5 + 0.5 min(flex / 90 deg, 1))``, so
      joints that the action flexes more vary more (tighter or looser grasps, a narrower or
      wider preshape); thumb MCP and IP with half, CMC flexion with 0.3 of that;
    * ``opposition``: the thumb turns across the palm: CMC abduction 1, CMC flexion 0.8,
      MCP and IP -0.3 (times ``w_k``);
    * ``spread``: the fingers spread away from the middle finger, by
      ``0.6 + 0.4 min(spread / 20 deg, 1)`` times 1, 0.3, 0.8, 1 (index to little) and
      the thumb's CMC abduction by 0.4;
    * ``progression``: flexion grows from the index (-1) to the little finger (+1)
      (``w_k w_j``).

    Each is scaled to max |entry| 1; the generator multiplies it by an amplitude in degrees.
    """
    keys = np.rad2deg(action.key_postures).reshape(3, 5, 4)
    D = np.zeros((4, 3, 5, 4))
    flex = np.abs(keys[:, 1:, 1:])
    curl = (0.5 + 0.5 * np.minimum(flex / 90.0, 1.0)) * _FLEX_WEIGHT
    D[0, :, 1:, 1:] = curl
    D[0, :, 0, 2:] = 0.5 * (0.5 + 0.5 * np.minimum(np.abs(keys[:, 0, 2:]) / 90.0, 1.0))
    D[0, :, 0, 1] = 0.3
    D[1, :, 0] = [1.0, 0.8, -0.3, -0.3]
    spread = np.abs(keys[:, 1:, 0])
    D[2, :, 1:, 0] = (0.6 + 0.4 * np.minimum(spread / 20.0, 1.0)) * _SPREAD_WEIGHT[1:] * _SPREAD_SIGN[1:]
    D[2, :, 0, 0] = _SPREAD_WEIGHT[0]
    D[3, :, 1:, 1:] = _PROGRESSION[:, None] * _FLEX_WEIGHT
    D *= _KEY_WEIGHT[None, :, None, None]
    D /= np.abs(D).reshape(4, -1).max(axis=1)[:, None, None, None]
    return D.reshape(4, 3, N_FINGER_ANGLES)
