"""The colours every view of a run shares (Rerun, Foxglove, PNG plots), so a model or a skeleton
looks the same wherever a reader meets it.

Models: ``free`` grey, then the actions in the priors' order in 20 distinct colours (matplotlib's
tab10, then the light halves of tab20), repeating only beyond 20 actions. Blue, the estimate's
colour, comes last, and gold, the ground truth's, white, the smoothed estimate's, and magenta, the marks of
what an occlusion hid, are not among them.
"""

from __future__ import annotations

import numpy as np

MODEL_PALETTE = np.array([
    [150, 150, 150],
    [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [23, 190, 207],
    [227, 119, 194], [140, 86, 75], [188, 189, 34], [127, 127, 127], [255, 187, 120],
    [152, 223, 138], [255, 152, 150], [197, 176, 213], [158, 218, 229], [247, 182, 210],
    [196, 156, 148], [219, 219, 141], [57, 59, 121], [174, 199, 232], [31, 119, 180],
], dtype=np.uint8)
"""RGB of model id 0 (free) and of the actions 1..20."""

ESTIMATE = (60, 140, 255)
"""The tracker's estimate: blue."""
TRUTH = (255, 215, 0)
"""Ground truth: gold."""
OCCLUDED = (150, 150, 150)
"""Keypoints that the recording saw and the run's occlusion hid from the tracker: grey."""
SMOOTHED = (250, 250, 250)
"""The smoothed estimate (``replay run --smooth``): white, a colour no model, no skeleton and no series has (the
magenta it had read as the purple and pink models' particles)."""
HIDDEN = (255, 0, 255)
"""Rerun's marks of what the run's occlusion hid (rings in the camera view, the strip under the posterior):
magenta, apart from every other colour of the camera view."""
RUN_A = (31, 119, 180)
"""``replay diff``'s run A: blue, as an estimate."""
RUN_B = (255, 0, 255)
"""``replay diff``'s run B: magenta, apart from A's blue and the ground truth's gold (orange was next to gold)."""
OBSERVED = (40, 200, 70)
"""Keypoints the tracker saw (where a view does not colour them by confidence): green."""


def model_colors(ids: np.ndarray | int) -> np.ndarray:
    """RGB colours (..., 3) uint8 of model ids (0 free, k the k-th action)."""
    ids = np.asarray(ids)
    actions = (ids - 1) % (len(MODEL_PALETTE) - 1) + 1
    return MODEL_PALETTE[np.where(ids == 0, 0, actions)]


def model_color_float(index: int) -> tuple[float, float, float]:
    """One model's colour as matplotlib's (r, g, b) in [0, 1]."""
    r, g, b = (int(c) for c in model_colors(index))
    return r / 255.0, g / 255.0, b / 255.0
