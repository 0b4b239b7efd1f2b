"""tracking.finger_anatomy: valid postures outside the grasps pass, the fits' anatomically odd ones are flagged."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handreplay.formats.recording_io import read_recording
from handreplay.tracking.finger_anatomy import implausible_fingers

ROOT = Path(__file__).resolve().parents[1]


def _hand(*fingers: tuple[float, float, float, float]) -> np.ndarray:
    """Finger angles (20,) in radians from five (abduction, MCP, PIP, DIP) tuples in degrees, thumb first."""
    return np.radians(np.array(fingers, dtype=float)).ravel()


REST = (22.0, 37.0, 0.0, 21.0)  # the thumb at about the finger prior's mean
FLAT = (0.0, 0.0, 0.0, 0.0)
FIST = (0.0, 90.0, 87.0, 85.0)


def test_counting_postures_beyond_every_grasp_are_accepted() -> None:
    # STB counting's true postures (its 5th-95th percentiles): a fist, an index pointing, the thumb folded over
    # the palm, the little finger abducted, and the demo test's little finger at MCP 80, PIP 5, DIP 85.
    hands = [_hand(REST, FIST, FIST, FIST, FIST), _hand(REST, FLAT, FIST, FIST, FIST),
             _hand((50.0, 36.0, 70.0, 89.0), FLAT, FLAT, FLAT, FLAT), _hand((4.0, -32.0, 2.0, 3.0), FLAT, FLAT, FLAT, FLAT),
             _hand(REST, FLAT, FLAT, (-18.0, 1.0, 0.0, 1.0), (-36.0, 2.0, 0.0, 1.0)),
             _hand(REST, FLAT, FLAT, FLAT, (0.0, 80.0, 5.0, 85.0)),
             _hand(REST, (0.0, -30.0, 5.0, 0.0), FLAT, FLAT, FLAT)]  # a finger hyperextended at the MCP alone
    assert not implausible_fingers(np.stack(hands)).any()


def test_the_documented_ambiguities_are_flagged_on_their_finger() -> None:
    claw = _hand(REST, FLAT, FLAT, (8.0, -23.0, 110.0, 33.0), FLAT)  # the demo's ring finger (MCP -23, PIP 110)
    backwards = _hand(REST, FLAT, FLAT, FLAT, (-5.0, -26.0, -10.0, -15.0))  # STB frame 100's little finger
    thumb = _hand((-50.0, -15.0, 80.0, 27.0), FLAT, FLAT, FLAT, FLAT)  # a thumb flipped across its abduction
    pip = _hand(REST, (0.0, 20.0, -13.0, 4.0), FLAT, FLAT, FLAT)
    flags = implausible_fingers(np.stack([claw, backwards, thumb, pip]))
    assert flags.tolist() == [[False, False, False, True, False], [False, False, False, False, True],
                              [True, False, False, False, False], [False, True, False, False, False]]
    assert implausible_fingers(claw).shape == (5,)


def test_no_true_posture_of_the_bundled_recordings_is_doubted() -> None:
    # the demo's held-out subject and the six synthetic training subjects: every frame a valid hand
    for name in ("recordings/demo.mcap", "recordings/train/synth-s00.mcap", "recordings/train/synth-s03.mcap"):
        poses = read_recording(ROOT / name).poses
        assert not implausible_fingers(poses[:, 7:]).any(), name
