"""Per-view metrics of a run of a multi-camera recording (docs/METRICS.md, "Several cameras").

A run's estimate is one hand in the rig frame (camera 0's), however many views the tracker fused: its 3D
metrics are computed once. What differs per camera is the 2D error: the estimate projected through camera
``c`` (``RigCamera.project``) against that view's truth projection (``px_cam<c>``) and against the keypoints
that view observed (``obs_px_cam<c>``). Camera 0's are ``px`` and ``obs_px``, as for one camera. The keys
exist only for cameras a recording has, so that the rows, tables and CSV files of one-camera runs keep
their columns (and bytes).
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping

import numpy as np

from handreplay.formats.recording import Recording
from handreplay.tracking.metrics import masked_mean, pixel_errors, scored_mask

VIEW_METRICS = {"px": "2D error in camera {c}, all keypoints, against the true projection (px)",
                "obs_px": "2D error in camera {c} against its visible observations (px)"}
"""Per-view metric stem -> what it is (``{c}``: the camera)."""
VIEW_LABELS = {"px": "2D px camera {c}", "obs_px": "2D px (observed) camera {c}"}
"""Per-view metric stem -> its column heading."""
TABLE_VIEW_METRICS = ("px",)
"""The per-view metrics the Markdown tables show (beside camera 0's ``px``); CSV files have every one."""
_KEY = re.compile(r"^(?P<stem>[a-z_]+)_cam(?P<c>[1-9][0-9]*)$")


def view_key(stem: str, c: int) -> str:
    """The metric key of ``stem`` (``px``, ``obs_px``) in camera ``c`` >= 1."""
    return f"{stem}_cam{c}"


def parse_view_key(key: str) -> tuple[str, int] | None:
    """(stem, camera) of a per-view metric key, None for any other key."""
    match = _KEY.match(key)
    if match is None or match["stem"] not in VIEW_METRICS:
        return None
    return match["stem"], int(match["c"])


def view_metrics(run_joints: np.ndarray, frames: np.ndarray, recording: Recording,
                 scored: np.ndarray | None = None) -> dict[str, tuple[float, int]]:
    """Cameras 1, 2, ... of ``recording``: each per-view metric as (mean, count) for the run's rig-frame
    joints ``run_joints`` (T, 21, 3) at recording ``frames`` (T,); empty for a one-camera recording.
    ``scored`` (21,) bool: the joints scored (None: all; ``tracking.metrics.scored_joints``)."""
    out: dict[str, tuple[float, int]] = {}
    truth = recording.joints[frames] if recording.joints is not None else None
    for c, view in enumerate(recording.views, start=1):
        uv = view.camera.project(run_joints)
        if truth is not None:
            out[view_key("px", c)] = masked_mean(pixel_errors(uv, view.camera.project(truth)), scored)
        observed = view.keypoints[frames]
        out[view_key("obs_px", c)] = masked_mean(pixel_errors(uv, observed[..., :2]),
                                                 scored_mask(observed[..., 2] > 0, scored))
    return out


def view_keys(keys: Iterable[str]) -> list[str]:
    """The per-view metric keys among ``keys``, by camera then in ``VIEW_METRICS`` order."""
    stems = list(VIEW_METRICS)
    found = {k: p for k in keys if (p := parse_view_key(k)) is not None}
    return sorted(found, key=lambda k: (found[k][1], stems.index(found[k][0])))


def view_label(key: str, labels: Mapping[str, str]) -> str:
    """A column's heading: ``labels``' where it has one, a per-view metric's own, else the key."""
    if key in labels:
        return labels[key]
    parsed = parse_view_key(key)
    return VIEW_LABELS[parsed[0]].format(c=parsed[1]) if parsed is not None else key
