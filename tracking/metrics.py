"""Errors and recognition scores of estimates against ground truth (pure numerics; docs/METRICS.md).

The per-keypoint functions take arrays with the keypoints on the second-to-last axis and
return one error per keypoint, so callers choose which keypoints (visible, occluded, all)
to average. The sequence functions take one label and one decision per frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

FREE = "free"
"""Label and decision of frames that belong to no action (``tracking.tracker.MODEL_FREE``)."""


def joint_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Euclidean distance (..., 21) between estimated and true 3D joints (..., 21, 3), in their unit."""
    return np.linalg.norm(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float), axis=-1)


def wrist_aligned_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``joint_errors`` after moving both hands so their wrists (joint 0) coincide (..., 21).

    The wrist's own error is 0 by construction; what remains is the error of the hand's
    articulation and orientation, free of the depth ambiguity of a single camera.
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    return joint_errors(estimate - estimate[..., :1, :], truth - truth[..., :1, :])


MCP_JOINTS = (5, 9, 13, 17)
"""The four finger MCPs (index, middle, ring, little): the measured points nearest the wrist that every dataset's
layout and the hand model define alike."""


def mcp_aligned_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``joint_errors`` (..., 21) after moving both hands so the centroids of their four finger MCPs coincide.

    With m(x) = mean over k in {5, 9, 13, 17} of x_k: e_k = |(x̂_k - m(x̂)) - (x_k - m(x))|. The error of a
    recording whose joint 0 is not a measured wrist (``root_aligned_errors``): like the wrist-aligned error it
    is free of the global position (a single camera's depth), and it anchors the hands at a point the
    recording measures (four joints, not one) that every dataset and the model define alike.
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    index = list(MCP_JOINTS)
    return joint_errors(estimate - estimate[..., index, :].mean(axis=-2, keepdims=True),
                        truth - truth[..., index, :].mean(axis=-2, keepdims=True))


def root_aligned_errors(estimate: np.ndarray, truth: np.ndarray, wrist_measured: bool = True) -> np.ndarray:
    """The root-aligned error (..., 21) that ``wa_mpjpe_mm`` and lost tracks are scored by (docs/METRICS.md).

    ``wrist_aligned_errors`` where the truth's joint 0 is a measured wrist; ``mcp_aligned_errors`` where it is
    not (``formats.recording.wrist_is_measured``: e.g. STB, whose joint 0 is an estimate made from its palm
    centre and MCPs): aligning at an invented point would score the invention, not the tracker. Either way
    callers average keypoints 1-20.
    """
    return wrist_aligned_errors(estimate, truth) if wrist_measured else mcp_aligned_errors(estimate, truth)


def scored_joints(wrist_measured: bool = True) -> np.ndarray:
    """(21,) bool: the joints whose 3D and 2D errors are scored: all 21, or 1-20 where joint 0 is not measured."""
    scored = np.ones(21, dtype=bool)
    scored[0] = wrist_measured
    return scored


def scored_mask(mask: np.ndarray, scored: np.ndarray | None) -> np.ndarray:
    """``mask`` (..., 21) restricted to the ``scored`` joints (21,; ``scored_joints``); None scores every joint."""
    return mask if scored is None else mask & scored


def procrustes_align(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``estimate`` (..., 21, 3) moved by the similarity (scale s > 0, rotation R, translation t) that
    minimises sum_k |s R x_k + t - y_k|^2 onto ``truth`` (Umeyama 1991, "Least-squares estimation of
    transformation parameters between two point patterns"), per frame; proper rotations only.

    With centred points X, Y (rows) and the SVD X^T Y = U D V^T: R = V S U^T with S = diag(1, 1,
    sign det(V U^T)), s = tr(D S) / |X|_F^2, t = mean(y) - s R mean(x).
    """
    X = np.asarray(estimate, dtype=float)
    Y = np.asarray(truth, dtype=float)
    mx = X.mean(axis=-2, keepdims=True)
    my = Y.mean(axis=-2, keepdims=True)
    Xc, Yc = X - mx, Y - my
    U, D, Vt = np.linalg.svd(np.swapaxes(Xc, -1, -2) @ Yc)
    V = np.swapaxes(Vt, -1, -2)
    sign = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    sign = np.where(sign == 0.0, 1.0, sign)
    S = np.ones(D.shape)
    S[..., 2] = sign
    R = (V * S[..., None, :]) @ np.swapaxes(U, -1, -2)
    norm = np.einsum("...ki,...ki->...", Xc, Xc)
    scale = np.einsum("...i,...i->...", D, S) / np.where(norm > 0, norm, 1.0)
    return scale[..., None, None] * (Xc @ np.swapaxes(R, -1, -2)) + my


def procrustes_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``joint_errors`` (..., 21) after ``procrustes_align``: the PA-MPJPE of the hand-pose literature.

    Scale, rotation and translation of the whole hand are removed, so what remains is the error of
    its articulation and proportions, free of the size-depth ambiguity of a single camera.
    """
    return joint_errors(procrustes_align(estimate, truth), truth)


LOST_ERROR_MM = 30.0
"""A frame is off track when its wrist-aligned error (mean over keypoints 1-20) exceeds this (mm)."""
LOST_MIN_FRAMES = 10
"""A track is lost where at least this many consecutive frames are off track (a third of a second at 30 fps)."""


def lost_frames(frame_errors_mm: np.ndarray, observed: np.ndarray | None = None, threshold_mm: float = LOST_ERROR_MM,
                min_frames: int = LOST_MIN_FRAMES) -> np.ndarray:
    """(T,) bool: frames inside a run of at least ``min_frames`` consecutive frames whose error (mm)
    exceeds ``threshold_mm``. A frame not ``observed`` (T,) bool (the recording shows too little of the
    hand there: it is out of the image, nobody can track it) or with a NaN error breaks a run. A
    sequence has lost its track when any frame is True."""
    above = np.asarray(frame_errors_mm, dtype=float) > threshold_mm
    if observed is not None:
        above &= np.asarray(observed, dtype=bool)
    out = np.zeros(above.shape, dtype=bool)
    start = None
    for t, a in enumerate([*above.tolist(), False]):
        if a and start is None:
            start = t
        elif not a and start is not None:
            if t - start >= min_frames:
                out[start:t] = True
            start = None
    return out


def pixel_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance in pixels (..., 21) between estimated and reference keypoints (..., 21, 2)."""
    return np.linalg.norm(np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float), axis=-1)


def angle_errors(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Absolute angle differences in radians, wrapped to [0, pi]: |atan2(sin d, cos d)|, d = est - truth."""
    d = np.asarray(estimate, dtype=float) - np.asarray(truth, dtype=float)
    return np.abs(np.arctan2(np.sin(d), np.cos(d)))


def masked_mean(values: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, int]:
    """(mean of ``values`` where ``mask``, count); (NaN, 0) when the mask selects nothing.

    The count lets callers pool means over runs exactly: sum(mean * count) / sum(count).
    """
    values = np.asarray(values, dtype=float)
    selected = values if mask is None else values[np.broadcast_to(np.asarray(mask, dtype=bool), values.shape)]
    n = int(selected.size)
    return (float(selected.mean()) if n else float("nan")), n


@dataclass(frozen=True)
class Segment:
    """A maximal run of frames [start, stop) with one label."""

    label: str
    start: int
    stop: int


def segments(labels: Sequence[str]) -> list[Segment]:
    """The maximal runs of equal consecutive labels, in order."""
    out: list[Segment] = []
    start = 0
    for t in range(1, len(labels) + 1):
        if t == len(labels) or labels[t] != labels[start]:
            out.append(Segment(str(labels[start]), start, t))
            start = t
    return out


def decision_correct(decisions: Sequence[str], labels: Sequence[str]) -> np.ndarray:
    """(T,) bool: the frame's decision names its label (``free`` or the action)."""
    if len(decisions) != len(labels):
        raise ValueError(f"{len(decisions)} decisions for {len(labels)} labels")
    return np.array([d == lab for d, lab in zip(decisions, labels, strict=True)], dtype=bool)


def switching_latencies(decisions: Sequence[str], labels: Sequence[str]) -> list[int | None]:
    """Per labelled action segment: frames from its first frame to the first decision naming it.

    ``None`` where the decision never names the action inside the segment (a missed
    execution). A segment entered while the decision already names its action has latency 0.
    """
    decided = decision_correct(decisions, labels)
    out: list[int | None] = []
    for seg in segments(labels):
        if seg.label == FREE:
            continue
        hits = np.flatnonzero(decided[seg.start:seg.stop])
        out.append(int(hits[0]) if hits.size else None)
    return out


def action_fraction(decisions: Sequence[str]) -> float:
    """Share of frames decided for an action (not ``free``); NaN for no frames."""
    if not len(decisions):
        return float("nan")
    return float(np.mean([d != FREE for d in decisions]))


def confusion_counts(labels: Sequence[str], decisions: Sequence[str], classes: Sequence[str]) -> np.ndarray:
    """(C, C) int: row = true label, column = decision, over frames whose label and decision are in ``classes``."""
    index = {c: i for i, c in enumerate(classes)}
    counts = np.zeros((len(classes), len(classes)), dtype=np.int64)
    for lab, d in zip(labels, decisions, strict=True):
        if lab in index and d in index:
            counts[index[lab], index[d]] += 1
    return counts


def execution_labels(decisions: Sequence[str], labels: Sequence[str]) -> list[tuple[str, str]]:
    """Per labelled action segment: (its label, the action decided over it).

    The action decided over an execution is the action the decisions name on most of its
    frames (ties: the first of them in the segment); ``free`` where no frame of it is decided
    for an action (a missed execution).
    """
    if len(decisions) != len(labels):
        raise ValueError(f"{len(decisions)} decisions for {len(labels)} labels")
    out: list[tuple[str, str]] = []
    for seg in segments(labels):
        if seg.label == FREE:
            continue
        named = [d for d in decisions[seg.start:seg.stop] if d != FREE]
        if not named:
            out.append((seg.label, FREE))
            continue
        counts: dict[str, int] = {}
        for d in named:
            counts[d] = counts.get(d, 0) + 1
        out.append((seg.label, max(counts, key=lambda k: (counts[k], -named.index(k)))))
    return out


def late_execution_mask(labels: Sequence[str], skip: float = 1.0 / 3.0) -> np.ndarray:
    """(T,) bool: frames of action segments after their first ``skip`` (the start postures of actions look alike)."""
    mask = np.zeros(len(labels), dtype=bool)
    for seg in segments(labels):
        if seg.label != FREE:
            first = seg.start + int(np.ceil(skip * (seg.stop - seg.start)))
            mask[first:seg.stop] = True
    return mask
