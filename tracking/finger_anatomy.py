"""Finger postures a healthy hand does not take: the anatomical test behind lost-track recovery's ``implausible``.

A 2D keypoint fit cannot always tell a finger's postures apart: a finger flexed at its MCP joint and
one hyperextended at the MCP and flexed further at the PIP project to nearly the same pixels (seen on
the demo with an estimated shape: the ring finger at MCP -23 deg, PIP 110 deg, within 1 px of every
keypoint, 50 mm from the truth). ``tracking.track_recovery`` tests such a finger restarted from its mean
posture. Which postures to doubt used to be the grasp Gaussian's 0.999 quantile alone
(``FingerPrior.implausible``), but any posture the grasps never showed lies beyond it: on STB counting
(real free motion) 90 % of the true postures have a finger beyond it, so the recovery tested every few
frames and replaced valid postures by refits that fitted the 1 px keypoint noise a little better and the
finger worse. The recovery now asks the quantile only while the grasps explain the hand, and this test on
every frame: it flags the postures that anatomy rules out or makes rare, whatever the motion (angles in
degrees, the hand model's convention: flexion positive; ``tracking.hand_model``):

- claw (the intrinsic-minus posture): a finger's MCP hyperextended past ``CLAW_MCP_DEG`` with its PIP
  flexed past ``CLAW_PIP_DEG``: ``mcp < -10 and pip > 60``, the documented ambiguity;
- bent backwards: the MCP hyperextended past ``CLAW_MCP_DEG`` with the PIP hyperextended too
  (``mcp < -10 and pip < 0``: the fit's mirror image of a finger flexed at both, seen on STB frames 95-120
  as a little finger at MCP -26, PIP -10, DIP -15 whose truth was 38, 15, 15), or the PIP alone
  hyperextended past ``PIP_HYPEREXTENSION_DEG`` (``pip < -10``): a healthy PIP extends a few degrees at most
  (its volar plate stops it);
- a thumb adducted into the palm, CMC abduction below ``THUMB_ADDUCTION_DEG`` (``abduction < -15``): the
  index metacarpal stops it; a fit gets there by flipping the thumb to the far side of its abduction (-50
  where the truth was +50 degrees).

The thresholds are anatomy's, checked on the true postures of the training frames (DexYCB subjects 01-07
and synthetic s00..s05, 13826 frames): the test flags 0.75 % of them (claws in a few MANO fits of grasps;
thumb none, the lowest training abduction is -12 degrees), and none of STB counting's 1500 true postures:
a counting hand is valid, so it is not doubted. Which kinds of posture to list was read off the refits the
old test made on all 1500 STB frames (issue 21's measurement), so STB is not an untouched test of the list.
"""

from __future__ import annotations

import numpy as np

CLAW_MCP_DEG = -10.0
CLAW_PIP_DEG = 60.0
PIP_HYPEREXTENSION_DEG = -10.0
THUMB_ADDUCTION_DEG = -15.0


def implausible_fingers(angles: np.ndarray) -> np.ndarray:
    """(..., 5) bool: which fingers of finger angles (..., 20) (radians) take a posture of the module docstring
    (thumb first, each finger's angles abduction, MCP, PIP, DIP as in ``tracking.hand_model``)."""
    a = np.rad2deg(np.asarray(angles, dtype=float)).reshape(*np.shape(angles)[:-1], 5, 4)
    mcp, pip = a[..., 1:, 1], a[..., 1:, 2]
    fingers = ((mcp < CLAW_MCP_DEG) & ((pip > CLAW_PIP_DEG) | (pip < 0.0))) | (pip < PIP_HYPEREXTENSION_DEG)
    thumb = a[..., 0, 0] < THUMB_ADDUCTION_DEG
    return np.concatenate([thumb[..., None], fingers], axis=-1)


__all__ = ["CLAW_MCP_DEG", "CLAW_PIP_DEG", "PIP_HYPEREXTENSION_DEG", "THUMB_ADDUCTION_DEG", "implausible_fingers"]
