"""The rig of a multi-camera recording in Rerun: one image plane per camera, every camera's pose in 3D.

Camera 0 keeps the one-camera layout (``world/camera``: its frame is the rig frame, so its pinhole sits at
``world``'s origin). Camera ``c >= 1`` is ``world/camera<c>`` (the recording's frame id,
``schemas.camera_frame_id``): a static ``Transform3D`` with its pose in the rig frame (``RigCamera.position``,
``orientation``: what a ``foxglove.FrameTransform`` from the rig to the camera holds) and its ``Pinhole``, so
that the 3D view draws its frustum where the camera stands, and its 2D entities (``keypoints``, ``estimate``,
``ground_truth``, ``smoothed``, ``image``) lie on its own image plane. A one-camera recording logs nothing here.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from handreplay.schemas import camera_frame_id
from handreplay.tracking.rig import Rig, RigCamera
from handreplay.tracking.rotations import quat_to_matrix

CAMERA_2D_ENTITIES = ("keypoints", "estimate", "ground_truth", "occluded", "smoothed", "image")
"""What a camera's image plane holds (the run adds estimate, ground truth, rings and the smoothed estimate)."""
IMAGE_PLANE_M = 0.05
"""Depth of a camera frustum's image plane in 3D: a marker of where the camera is and looks, small beside a
hand half a metre away (at 0.3 m its lines filled the 3D view)."""
RIG_IMAGE_PLANE_M = 0.15
"""The frustums' depth in the rig view (an override of that view alone): seen from a metre, a camera's shape
and where it looks read at a glance; the hand's views keep ``IMAGE_PLANE_M``."""
RIG_GRID_COLUMNS = 2
"""Camera views a row, beyond two cameras (two stack one above the other)."""


def camera_entity(c: int) -> str:
    """Camera ``c``'s entity: ``world/camera`` for camera 0, ``world/camera<c>`` beyond."""
    return f"world/{camera_frame_id(c)}"


def camera_name(c: int) -> str:
    """Camera ``c``'s view in a blueprint: ``camera`` for camera 0 (as for one camera), ``camera <c>`` beyond."""
    return "camera" if c == 0 else f"camera {c}"


def spatial_3d_contents(n_cameras: int, extra: Sequence[str] = ()) -> list[str]:
    """The 3D views' contents: everything under ``world`` but the cameras' 2D content (drawn on each image
    plane in 3D it would be a second skeleton beside the real one), and ``extra`` left out; the frustums stay."""
    return ["+ /world/**", *(f"- /{camera_entity(c)}/{name}" for c in range(n_cameras) for name in CAMERA_2D_ENTITIES),
            *(f"- /{e}" for e in extra)]


def log_rig(stream: rr.RecordingStream, cameras: Sequence[RigCamera]) -> None:
    """Cameras 1, 2, ... (``cameras``: the rig's cameras after camera 0) with their pose and pinhole, static."""
    for c, rig_camera in enumerate(cameras, start=1):
        w, x, y, z = rig_camera.orientation
        camera = rig_camera.camera
        entity = camera_entity(c)
        stream.log(entity, rr.Transform3D(translation=list(rig_camera.position), quaternion=rr.Quaternion(
            xyzw=[x, y, z, w])), static=True)
        stream.log(entity, rr.Pinhole(image_from_camera=camera.K, resolution=[camera.width, camera.height],
                                      camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=IMAGE_PLANE_M),
                   static=True)


def camera_views(n_cameras: int, default: rr.AsComponents, first: str = "camera") -> rrb.Container | rrb.View:
    """The camera view (one camera, named ``first``), or every camera's view: two one above the other, more in
    a grid."""
    views = [rrb.Spatial2DView(name=first if c == 0 else camera_name(c), origin=camera_entity(c), defaults=[default])
             for c in range(n_cameras)]
    if n_cameras == 1:
        return views[0]
    if n_cameras == 2:
        return rrb.Vertical(*views, name="cameras")
    return rrb.Grid(*views, grid_columns=RIG_GRID_COLUMNS, name="cameras")


RIG_EYE_DIRECTION = (0.6, -0.75, -0.3)
"""Where the rig view's eye sits from what the cameras look at: above (-y), to the right and behind camera 0."""
RIG_EYE_DISTANCE = 1.3
"""The eye's distance from that point, in units of the farthest camera's: every frustum in sight."""


def rig_target(rig: Rig) -> np.ndarray:
    """The point the cameras look at: nearest (least squares) to every optical axis; for axes that (nearly)
    never meet, as a parallel stereo pair's, 0.5 m in front of the cameras' mean position."""
    positions = np.array([c.position for c in rig.cameras])
    axes = np.stack([quat_to_matrix(np.array(c.orientation))[:, 2] for c in rig.cameras])
    normal = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]  # projections off each axis
    A, b = normal.sum(axis=0), np.einsum("nij,nj->i", normal, positions)
    if np.linalg.cond(A) > 1e6:
        return np.asarray(positions.mean(axis=0) + 0.5 * axes.mean(axis=0), dtype=float)
    return np.asarray(np.linalg.solve(A, b), dtype=float)


def rig_view(rig: Rig, extra: Sequence[str] = ()) -> rrb.Spatial3DView:
    """The whole rig in 3D: every camera's frustum and the hand between them, seen from above and behind."""
    target = rig_target(rig)
    reach = max(float(np.linalg.norm(np.array(c.position) - target)) for c in rig.cameras)
    direction = np.array(RIG_EYE_DIRECTION) / np.linalg.norm(RIG_EYE_DIRECTION)
    eye = target + RIG_EYE_DISTANCE * max(reach, 0.1) * direction
    return rrb.Spatial3DView(name=f"rig ({len(rig)} cameras)", origin="world",
                             defaults=[rr.Points3D.from_fields(show_labels=False)],
                             contents=spatial_3d_contents(len(rig), extra),
                             overrides={camera_entity(c): rr.Pinhole.from_fields(image_plane_distance=RIG_IMAGE_PLANE_M)
                                        for c in range(len(rig))},
                             eye_controls=rrb.EyeControls3D(position=tuple(eye.tolist()),
                                                            look_target=tuple(target.tolist()),
                                                            eye_up=(0.0, -1.0, 0.0)))


def project_views(cameras: Sequence[RigCamera], joints: np.ndarray) -> list[np.ndarray]:
    """(..., 21, 3) rig-frame joints in every camera of ``cameras``: a (..., 21, 2) array each."""
    return [c.project(joints) for c in cameras]
