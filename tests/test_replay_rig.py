"""Replay with several cameras (issue 24 item 4): in Rerun each camera's image plane (its keypoints, the
estimate reprojected, the ground truth), every camera's pose in 3D, and one-camera logs as they were;
`replay diff` in every camera; the run file's Foxglove views on the recording's rig."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from support import rrd_columns

import handreplay.schemas as S
from handreplay.formats.recording import View
from handreplay.formats.recording_io import RecordingReader, read_recording, write_recording
from handreplay.formats.run_file import read_run
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main
from handreplay.replay.rerun_recording import SPATIAL_3D_CONTENTS, blueprint, write_rrd
from handreplay.replay.rerun_rig import RIG_IMAGE_PLANE_M, rig_target, rig_view, spatial_3d_contents
from handreplay.replay.rerun_run import RING_RADIUS_PX, run_blueprint
from handreplay.tracking.camera import Camera
from handreplay.tracking.metrics import pixel_errors
from handreplay.tracking.rig import RigCamera, ring_rig
from handreplay.tracking.rotations import quat_to_matrix

FRAMES = 30
_BONES = np.array(S.SKELETON_EDGES).reshape(-1)


@pytest.fixture(scope="module")
def two_views(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    """A two-camera synthetic recording, an lm run of its first frames (its Rerun log beside it)."""
    folder = tmp_path_factory.mktemp("two_views")
    recording, run, rrd = folder / "two.mcap", folder / "two-lm.mcap", folder / "two-lm.rrd"
    assert recorder_main(["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4", "--cameras", "2",
                          "--out", str(recording)]) == 0
    assert replay_main(["run", str(recording), "--tracker", "lm", "--smooth", "--frames", f"0:{FRAMES}",
                        "--no-timings", "--out", str(run), "--rrd", str(rrd)]) == 0
    return recording, run, rrd


def _views(item: object) -> list:
    if isinstance(item, rrb.Container):
        return [v for child in item.contents for v in _views(child)]
    return [item]


def test_rig_target_is_where_a_ring_of_cameras_looks() -> None:
    centre = np.array([0.0, 0.0, 0.55])  # on camera 0's axis: every axis passes through it
    rig = ring_rig(Camera(), centre, np.array([90.0, 180.0]), np.array([10.0, -5.0]))
    np.testing.assert_allclose(rig_target(rig), centre, atol=1e-9)
    # A parallel stereo pair's axes never meet: half a metre in front of the pair.
    pair = ring_rig(Camera(), np.array([0.0, 0.0, 1e9]), np.array([0.0]), np.array([0.0]))
    assert np.isfinite(rig_target(pair)).all()


def test_one_camera_blueprints_and_contents_are_those_of_one_camera() -> None:
    assert spatial_3d_contents(1) == SPATIAL_3D_CONTENTS
    for bp in (blueprint(), run_blueprint(("free", "grasp"), True)):
        names = [v.name for v in _views(bp.root_container)]
        assert "camera" in names and not any(n.startswith(("camera ", "rig")) for n in names)


def test_a_rig_blueprint_has_a_view_per_camera_and_the_rig_in_3d() -> None:
    rig = ring_rig(Camera(), np.array([0.0, 0.0, 0.5]), np.array([120.0, 240.0]), np.array([0.0, 20.0]))
    views = {v.name: v for v in _views(run_blueprint(("free", "grasp"), True, rig=rig).root_container)}
    assert [views[n].origin for n in ("camera", "camera 1", "camera 2")] == ["world/camera", "world/camera1",
                                                                            "world/camera2"]
    # Neither 3D view draws a camera's 2D content on its image plane; the rig view shows every frustum large.
    for name in ("3D", "rig (3 cameras)"):
        contents = repr(views[name].contents)
        assert all(f"/world/camera{c}/{e}" in contents for c in ("", "1", "2") for e in ("keypoints", "estimate"))
    overrides = rig_view(rig).visualizer_overrides
    assert sorted(overrides) == ["world/camera", "world/camera1", "world/camera2"]
    assert all(f"{RIG_IMAGE_PLANE_M:.3f}" in repr(o)[:60] or "0.15" in repr(o) for o in overrides.values())


def test_view_of_a_two_camera_recording_logs_each_camera(two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    recording, _, _ = two_views
    out = tmp_path / "rec.rrd"
    assert replay_main(["view", str(recording), "--out", str(out)]) == 0
    cols, rec = rrd_columns(out), read_recording(recording)
    camera = rec.views[0].camera
    static = cols["/world/camera1 (static)"]
    translation = next(v for k, v in static.items() if k.endswith("translation") and v[0] is not None)[0][0]
    quaternion = next(v for k, v in static.items() if k.endswith("quaternion") and v[0] is not None)[0][0]
    np.testing.assert_allclose(translation, camera.position, atol=1e-6)
    w, x, y, z = camera.orientation
    np.testing.assert_allclose(quaternion, [x, y, z, w], atol=1e-6)
    # The pose logged is the camera's in the rig: its optical axis points at the hand.
    axis = quat_to_matrix(np.array(camera.orientation))[:, 2]
    assert rec.joints is not None
    to_hand = rec.joints[0].mean(axis=0) - np.array(camera.position)
    assert axis @ to_hand / np.linalg.norm(to_hand) > 0.9
    image_from_camera = next(v for k, v in static.items() if k.endswith("image_from_camera") and v[0] is not None)
    np.testing.assert_allclose(np.asarray(image_from_camera[0][0]).reshape(3, 3).T, camera.camera.K, atol=1e-6)
    # Camera 1's keypoints are the view's visible ones, frame by frame.
    logged = cols["/world/camera1/keypoints"]
    assert logged["frame"] == list(range(rec.n_frames))
    for frame, positions in zip(logged["frame"], logged["Points2D:positions"], strict=True):
        kp = rec.views[0].keypoints[frame]
        np.testing.assert_allclose(positions, kp[kp[:, 2] > 0, :2], atol=1e-4)


def test_a_two_camera_run_draws_the_estimate_in_each_camera(two_views: tuple[Path, Path, Path],
                                                            tmp_path: Path) -> None:
    recording, run_path, rrd = two_views
    rec, run = read_recording(recording), read_run(run_path)
    camera = rec.views[0].camera
    assert rec.joints is not None and run.smoothed is not None
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(run_path), "--out", str(again)]) == 0
    for cols in (rrd_columns(rrd), rrd_columns(again)):  # `replay run`'s log, and `replay view RUN.mcap`'s
        estimate = cols["/world/camera1/estimate"]
        assert estimate["frame"] == run.frames.tolist()
        np.testing.assert_allclose(np.asarray(estimate["Points2D:positions"]), camera.project(run.joints), atol=1e-3)
        truth = cols["/world/camera1/ground_truth"]  # the finger bands: wrist first, then the fingertips
        strips = np.asarray(truth["LineStrips2D:strips"][0])
        uv = camera.project(rec.joints[run.frames[0]])
        np.testing.assert_allclose(strips[0], uv[[0, 1, 2, 3, 4]], atol=1e-3)
        errors = [v[0] for v in cols["/error/pixels_camera1"]["Scalars:scalars"]]
        expected = pixel_errors(camera.project(run.joints), camera.project(rec.joints[run.frames])).mean(axis=1)
        np.testing.assert_allclose(errors, expected, atol=1e-3)
        smoothed = np.asarray(cols["/world/camera1/smoothed"]["LineStrips2D:strips"][0])
        np.testing.assert_allclose(smoothed[0], camera.project(run.smoothed.joints[0])[[0, 1, 2, 3, 4]], atol=1e-3)
        assert "/world/camera1 (static)" in cols and "/world/camera2 (static)" not in cols
        legend = [row[0] for row in cols["/legend (static)"]["TextDocument:text"]]
        assert "**Cameras**: 2" in legend[-1]  # the legend says what the views of a rig show


def test_a_one_camera_run_logs_no_rig(two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    recording, _, _ = two_views
    one = tmp_path / "one.mcap"
    write_recording(one, dataclasses.replace(read_recording(recording), views=[]))
    rrd = tmp_path / "one.rrd"
    assert replay_main(["run", str(one), "--tracker", "lm", "--frames", "0:5", "--no-timings",
                        "--out", str(tmp_path / "one-lm.mcap"), "--rrd", str(rrd)]) == 0
    cols = rrd_columns(rrd)
    assert not [e for e in cols if e.startswith("/world/camera1") or "pixels_camera" in e]


def test_view_images_land_on_their_camera(tmp_path: Path) -> None:
    from support import make_recording

    rec = make_recording(6, full=False)
    camera = RigCamera.looking_at(Camera(), np.array([0.4, 0.0, 0.1]), np.array([0.0, 0.0, 0.5]))
    images = [bytes([7, i]) for i in range(6)]
    rec = dataclasses.replace(rec, views=[View(camera, rec.keypoints.copy(), rec.timestamps_ns + 5, images)])
    path, out = tmp_path / "r.mcap", tmp_path / "r.rrd"
    write_recording(path, rec)
    with RecordingReader(path) as reader:
        assert write_rrd(out, "t", reader.camera, reader.frames(), image_format=reader.image_format,
                         rig=reader.rig) == 6
    logged = rrd_columns(out)["/world/camera1/image"]
    assert logged["frame"] == list(range(6))
    assert [bytes(b[0]) for b in logged["EncodedImage:blob"]] == images


def test_diff_draws_both_runs_in_every_camera_each_its_own_way(two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    recording, a_path, _ = two_views
    b_path, rrd = tmp_path / "b.mcap", tmp_path / "d.rrd"
    assert replay_main(["run", str(recording), "--tracker", "lm-free", "--frames", "0:20", "--no-timings", "--no-rrd",
                        "--out", str(b_path)]) == 0
    assert replay_main(["diff", str(a_path), str(b_path), "--rrd", str(rrd)]) == 0
    cols, rec, a, b = rrd_columns(rrd), read_recording(recording), read_run(a_path), read_run(b_path)
    assert rec.joints is not None
    frames = list(range(20))  # the frames both runs hold
    for c, camera in enumerate(rec.rig.cameras):
        entity = "/world/camera" if c == 0 else f"/world/camera{c}"
        for name, joints in (("a", a.joints[:20]), ("b", b.joints), ("ground_truth", rec.joints[:20])):
            logged = cols[f"{entity}/{name}"]
            assert logged["frame"] == frames
            uv = camera.project(joints)
            if name == "a":  # A's thin bones
                np.testing.assert_allclose(np.asarray(logged["Points2D:positions"]), uv, atol=1e-3)
            else:  # B's and the ground truth's bands: six strips a frame, the thumb's first
                np.testing.assert_allclose(np.asarray([f[0] for f in logged["LineStrips2D:strips"]]),
                                           uv[:, [0, 1, 2, 3, 4]], atol=1e-3)
        # As the run view: the ground truth's wide band under B's narrower one, A's bones on top of both.
        order = {name: next(v[0][0] for k, v in cols[f"{entity}/{name} (static)"].items() if k.endswith("draw_order"))
                 for name in ("a", "b", "ground_truth")}
        assert order["ground_truth"] < order["b"] < order["a"]
        assert min(r for row in cols[f"{entity}/ground_truth"]["LineStrips2D:radii"] for r in row) > max(
            r for row in cols[f"{entity}/b"]["LineStrips2D:radii"] for r in row)
    assert "/world/camera1 (static)" in cols


def test_foxglove_draws_the_runs_estimate_in_every_camera_through_the_recordings_rig(
        two_views: tuple[Path, Path, Path]) -> None:
    """The run's /tf (world -> camera) and the recording's (camera -> camera1) make one tree: Foxglove carries
    the run's scene (frame ``camera``, the rig frame) into camera 1, where it lies on the view's projection."""
    recording, run_path, _ = two_views
    transforms, scenes = {}, []
    for path in (recording, run_path):
        with open(path, "rb") as f:
            for _, channel, _, message in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=[S.TOPIC_TF, S.TOPIC_RUN_SCENE]):
                if channel.topic == S.TOPIC_TF:
                    assert message.child_frame_id not in transforms  # one parent a frame: a tree
                    transforms[message.child_frame_id] = message
                else:
                    scenes.append(message)
    assert transforms["camera"].parent_frame_id == S.WORLD_FRAME_ID
    tf = transforms[S.camera_frame_id(1)]
    assert tf.parent_frame_id == S.CAMERA_FRAME_ID
    camera = read_recording(recording).views[0].camera
    q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z])
    position = np.array([tf.translation.x, tf.translation.y, tf.translation.z])
    run = read_run(run_path)
    for i, scene in enumerate(scenes):
        (estimate,) = [e for e in scene.entities if e.id == "estimate"]
        assert estimate.frame_id == S.CAMERA_FRAME_ID
        points = np.array([[p.x, p.y, p.z] for p in estimate.lines[0].points])
        in_camera1 = (points - position) @ quat_to_matrix(q)  # rig frame -> camera 1, as Foxglove's tf does
        np.testing.assert_allclose(camera.camera.project(in_camera1), camera.project(run.joints[i]), atol=1e-6)


def test_without_ground_truth_a_views_error_is_against_its_visible_keypoints(
        two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    recording, _, _ = two_views
    rec = read_recording(recording)
    view = rec.views[0]
    keypoints = view.keypoints.copy()
    keypoints[3, 5] = [np.nan, np.nan, 0.0]  # missing in camera 1: its x, y say nothing
    bare = dataclasses.replace(rec, joints=None, poses=None, labels=None, phase=None, fit_residual=None,
                               info=dataclasses.replace(rec.info, executions=[]),
                               views=[dataclasses.replace(view, keypoints=keypoints)])
    path, run_path, rrd = tmp_path / "bare.mcap", tmp_path / "bare-lm.mcap", tmp_path / "bare.rrd"
    write_recording(path, bare)
    assert replay_main(["run", str(path), "--tracker", "lm-free", "--frames", "0:8", "--no-timings",
                        "--out", str(run_path), "--rrd", str(rrd)]) == 0
    run = read_run(run_path)
    logged = rrd_columns(rrd)["/error/pixels_camera1"]
    uv = view.camera.project(run.joints)
    seen = keypoints[:8, :, 2] > 0
    expected = [float(np.linalg.norm(uv[t][seen[t]] - keypoints[t, seen[t], :2], axis=1).mean()) for t in range(8)]
    assert logged["frame"] == list(range(8))
    np.testing.assert_allclose([v[0] for v in logged["Scalars:scalars"]], expected, rtol=1e-5)


def test_each_fused_camera_has_its_annotations_and_rings_of_what_its_occlusion_hid(
        two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    """Camera 1's Foxglove annotations (/run/camera1/keypoints/annotations) draw the estimate projected through
    camera 1 and grey the keypoints the spec hid from camera 1 alone; the run's Rerun log rings them in camera 1.
    Camera 0 saw that finger, so its annotations and rings leave it alone."""
    recording, _, _ = two_views
    run_path, rrd = tmp_path / "occluded.run.mcap", tmp_path / "occluded.rrd"
    assert replay_main(["run", str(recording), "--tracker", "lm-free", "--frames", f"0:{FRAMES}", "--no-timings",
                        "--occlude", "cam1:finger=index@5-15", "--out", str(run_path), "--rrd", str(rrd)]) == 0
    annotations: dict[str, list] = {S.TOPIC_RUN_ANNOTATIONS: [], S.run_view_annotations_topic(1): []}
    with open(run_path, "rb") as f:
        for _, channel, _, message in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=list(annotations)):
            annotations[channel.topic].append(message)
    view = read_recording(recording).views[0]
    run = read_run(run_path)
    index = np.arange(5, 9)  # the index finger's keypoints
    cam0, cam1 = annotations[S.TOPIC_RUN_ANNOTATIONS], annotations[S.run_view_annotations_topic(1)]
    assert len(cam0) == len(cam1) == len(run.frames) == FRAMES
    for i, message in enumerate(cam1):
        bones = np.array([[q.x, q.y] for q in message.points[0].points]) - 0.5
        np.testing.assert_allclose(bones, view.camera.project(run.joints[i])[_BONES], atol=1e-6)
        denied = [p for p in message.points if p.type == p.POINTS and len(p.points) and p.thickness == 8.0]
        if 5 <= i < 15:
            (grey,) = denied
            np.testing.assert_allclose(np.array([[q.x, q.y] for q in grey.points]) - 0.5,
                                       view.keypoints[i, index, :2], atol=1e-4)
            assert message.texts[0].text.startswith(f"camera 1, frame {i}:")
        else:
            assert not denied, i
    assert not any(p.thickness == 8.0 for m in cam0 for p in m.points)  # camera 0 saw the finger throughout
    columns = rrd_columns(rrd)
    rings = columns["/world/camera1/occluded"]
    ringed = {frame for frame, strips in zip(rings["frame"], rings["LineStrips2D:strips"], strict=True) if strips}
    assert ringed == set(range(5, 15))
    for frame, strips in zip(rings["frame"], rings["LineStrips2D:strips"], strict=True):
        for strip, (u, v) in zip(strips if frame in ringed else [], view.keypoints[frame, index, :2] if frame in ringed
                                 else [], strict=True):
            assert np.allclose(np.linalg.norm(np.asarray(strip) - [u, v], axis=1), RING_RADIUS_PX, atol=1e-3)
    camera0 = columns.get("/world/camera/occluded", {"LineStrips2D:strips": []})
    assert not any(camera0["LineStrips2D:strips"])


def test_replay_view_of_a_run_file_rings_what_each_cameras_occlusion_hid(
        two_views: tuple[Path, Path, Path], tmp_path: Path) -> None:
    """``replay view`` of the run file draws each camera's occlusion again from the lineage: its rings are the
    run's own log's, camera by camera, frame by frame."""
    recording, _, _ = two_views
    run_path, rrd, viewed = tmp_path / "occluded.run.mcap", tmp_path / "occluded.rrd", tmp_path / "viewed.rrd"
    assert replay_main(["run", str(recording), "--tracker", "lm-free", "--frames", f"0:{FRAMES}", "--no-timings",
                        "--occlude", "cam1:finger=index@5-15,drop=0.2", "--out", str(run_path),
                        "--rrd", str(rrd)]) == 0
    assert replay_main(["view", str(run_path), "--out", str(viewed)]) == 0
    logged, redrawn = rrd_columns(rrd), rrd_columns(viewed)
    for entity in ("/world/camera1/occluded", "/world/camera/occluded"):
        assert logged[entity]["frame"] == redrawn[entity]["frame"]
        assert [np.asarray(s).tolist() for s in logged[entity]["LineStrips2D:strips"]] == \
            [np.asarray(s).tolist() for s in redrawn[entity]["LineStrips2D:strips"]], entity
    ringed = {f for f, s in zip(redrawn["/world/camera1/occluded"]["frame"],
                                redrawn["/world/camera1/occluded"]["LineStrips2D:strips"], strict=True) if len(s)}
    assert set(range(5, 15)) <= ringed  # the finger, and drop=0.2's keypoints of camera 1
