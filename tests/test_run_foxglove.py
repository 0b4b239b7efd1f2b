"""Run files that Foxglove draws: the well-known messages hold the run's own numbers, on sane times."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import handreplay.schemas as S
from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.colors import model_colors

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.fixture(scope="module")
def pf_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fox") / "pf.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "pf", "--particles", "64", "--frames", "40:70", "--seed", "2",
                        "--occlude", "finger=index@45-60", "--scene-particles", "5", "--no-rrd", "--no-timings",
                        "--out", str(out)]) == 0
    return out


def _decoded(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time, message)] decoded from the schemas stored in the file, as Foxglove does."""
    out: dict[str, list[tuple[int, object]]] = {}
    with open(path, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


def _rotate(q_xyzw: tuple[float, float, float, float], v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion (x, y, z, w): v + 2w (u x v) + 2 u x (u x v)."""
    x, y, z, w = q_xyzw
    u = np.array([x, y, z])
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def test_scene_and_annotations_hold_the_runs_estimate_and_the_ground_truth(pf_run: Path) -> None:
    run, rec, msgs = read_run(pf_run), read_recording(DEMO), _decoded(pf_run)
    scenes = [m for _, m in msgs[S.TOPIC_RUN_SCENE]]
    assert len(scenes) == len(run.frames) == 30
    for i, scene in enumerate(scenes):
        entities = {e.id: e for e in scene.entities}
        assert set(entities) == {"estimate", "ground_truth", "particles"}
        assert all(e.frame_id == S.CAMERA_FRAME_ID for e in entities.values())
        for name, joints in (("estimate", run.joints[i]), ("ground_truth", rec.joints[run.frames[i]])):
            (line,) = entities[name].lines
            points = np.array([[p.x, p.y, p.z] for p in line.points])
            assert np.allclose(points, joints)
            assert [tuple(line.indices[k:k + 2]) for k in range(0, 40, 2)] == list(S.SKELETON_EDGES)
        assert len(entities["particles"].lines) == 5
    annotations = [m for _, m in msgs[S.TOPIC_RUN_ANNOTATIONS]]
    edges = np.array(S.SKELETON_EDGES).reshape(-1)
    for i, a in enumerate(annotations):
        bones = np.array([[p.x, p.y] for p in a.points[0].points])
        assert np.allclose(bones, run.keypoints[i][edges] + 0.5)  # Foxglove's pixel origin is the corner
        assert a.texts[0].text.startswith(f"frame {run.frames[i]}: {run.decisions[i]}")
    # Frames 45-59 had the index finger hidden: those (and only those) frames carry the grey points.
    occluded = [i for i, a in enumerate(annotations) if len(a.points) == 3]
    assert [int(run.frames[i]) for i in occluded] == list(range(45, 60))
    assert all(len(annotations[i].points[2].points) == 4 for i in occluded)


def test_particles_in_the_scene_are_coloured_by_model_and_heaviest_first(pf_run: Path) -> None:
    msgs = _decoded(pf_run)
    with open(pf_run, "rb") as f:
        clouds = [m for _, _, m in make_reader(f).iter_messages(topics=[S.TOPIC_RUN_PARTICLES])]
    from handreplay.schemas.arrays import decode_array
    from handreplay.schemas.v1 import handreplay_pb2 as pb
    for (_, scene), raw in zip(msgs[S.TOPIC_RUN_SCENE], clouds, strict=True):
        cloud = pb.ParticleCloud.FromString(raw.data)
        weights, ids = decode_array(cloud.weights), decode_array(cloud.model_ids)
        order = np.argsort(-weights, kind="stable")[:5]
        lines = next(e for e in scene.entities if e.id == "particles").lines
        for line, k in zip(lines, order, strict=True):
            rgb = np.round(np.array([line.color.r, line.color.g, line.color.b]) * 255).astype(int)
            assert (rgb == model_colors(int(ids[k]))).all()
        alphas = [line.color.a for line in lines]
        assert alphas[0] == pytest.approx(1.0) and alphas == sorted(alphas, reverse=True)


def test_camera_transform_and_log_times(pf_run: Path) -> None:
    msgs, rec = _decoded(pf_run), read_recording(DEMO)
    ((t_tf, tf),) = msgs[S.TOPIC_TF]
    assert (tf.parent_frame_id, tf.child_frame_id) == (S.WORLD_FRAME_ID, S.CAMERA_FRAME_ID)
    q = (tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w)
    # OpenCV camera axes in Foxglove's world (x forward, y left, z up): z forward, x right, y down.
    assert np.allclose(_rotate(q, np.array([0.0, 0.0, 1.0])), [1, 0, 0])
    assert np.allclose(_rotate(q, np.array([1.0, 0.0, 0.0])), [0, -1, 0])
    assert np.allclose(_rotate(q, np.array([0.0, 1.0, 0.0])), [0, 0, -1])
    # One clock (schemas/RUNS.md): every log time and stamp is the recording's frame time.
    first = int(rec.timestamps_ns[40])
    assert t_tf == first
    for (t, est), (t2, scene) in zip(msgs[S.TOPIC_RUN_ESTIMATE], msgs[S.TOPIC_RUN_SCENE], strict=True):
        assert t == t2 == est.timestamp_ns
        assert scene.entities[0].timestamp.seconds * 10**9 + scene.entities[0].timestamp.nanos == t
    stamp = msgs[S.TOPIC_CALIBRATION][0][1].timestamp
    assert stamp.seconds * 10**9 + stamp.nanos == first


def test_scalars_are_the_runs_figures(pf_run: Path) -> None:
    run, msgs = read_run(pf_run), _decoded(pf_run)
    scalars = [m for _, m in msgs[S.TOPIC_RUN_SCALARS]]
    posterior = np.array([list(s.posterior) for s in scalars])
    assert np.allclose(posterior, run.posterior)
    relative = np.array([list(s.relative_log_evidence) for s in scalars])
    expected = run.log_evidence - run.log_evidence.max(axis=1, keepdims=True)
    # A model without evidence (-inf: no particle of it) has no finite difference: NaN, which plots leave out.
    assert np.allclose(relative, np.where(np.isfinite(expected), expected, np.nan), equal_nan=True)
    assert np.isnan(relative).any() and (np.nanmax(relative, axis=1) == 0).all()
    assert [s.model for s in scalars] == run.decisions
    assert [run.model_names[s.model_index] for s in scalars] == run.decisions
    assert np.mean([s.error_mm for s in scalars]) == pytest.approx(run.summary["mean_error_mm"])
    assert all(s.HasField("ess") and 0 < s.ess <= 64 for s in scalars)
    assert [s.hidden_keypoints for s in scalars] == list(run.hidden.sum(axis=1))


def test_no_foxglove_leaves_the_views_out(tmp_path: Path) -> None:
    out = tmp_path / "lm.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "0:5", "--no-rrd", "--no-foxglove",
                        "--out", str(out)]) == 0
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics == {S.TOPIC_CALIBRATION, S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION, S.TOPIC_RUN_FITS, S.TOPIC_RUN_SHAPE,
                      S.TOPIC_RUN_RECOVERY}


def test_the_foxglove_layout_names_only_topics_and_fields_runs_and_recordings_have() -> None:
    import json
    import re

    from handreplay.schemas.messages import MESSAGE_TYPES

    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    topics = {**S.RECORDING_TOPICS, **S.RUN_TOPICS}
    text = json.dumps(layout["configById"])
    used = set(re.findall(r'"(/[a-z_/]+)(?:\.[a-z_\[\]0-9.]+)?"', text))
    assert used and used <= set(topics), used - set(topics)
    for path in re.findall(r'"(/[a-z_/]+\.[a-z_\[\]0-9.]+)"', text):
        topic, field = path.split(".", 1)
        fields = MESSAGE_TYPES[topics[topic].schema].DESCRIPTOR.fields_by_name
        assert re.sub(r"\[\d+\]$", "", field) in fields, path
    # Every panel placed in the layout is configured, and every configured one placed.
    placed = set(re.findall(r'"([A-Za-z0-9]+![a-z]+)"', json.dumps(layout["layout"])))
    assert placed == set(layout["configById"])


@pytest.mark.parametrize("d", [2, 3])
def test_wire_points_give_the_messages_built_point_by_point(d: int) -> None:
    """``_wire_points`` (the views' fast path) parses into exactly the points built one object each: the same
    serialised bytes, zeros, negative zeros, NaN and huge values included."""
    from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
    from foxglove_schemas_protobuf.Point2_pb2 import Point2
    from foxglove_schemas_protobuf.Point3_pb2 import Point3
    from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation

    from handreplay.replay.run_foxglove import _wire_points

    values = np.random.default_rng(d).normal(size=(40, d)) * np.logspace(-3, 3, 40)[:, None]
    values[0], values[1, 0], values[2, -1], values[3, 0], values[4, 1] = 0.0, -0.0, np.nan, 1e300, -np.inf
    message, point, field = (LinePrimitive, Point3, "points") if d == 3 else (PointsAnnotation, Point2, "points")
    by_object = message(**{field: [point(**dict(zip("xyz", row))) for row in values.tolist()]})
    parsed = message()
    parsed.MergeFromString(_wire_points(values, message.DESCRIPTOR.fields_by_name[field].number))
    assert parsed.SerializeToString() == by_object.SerializeToString()
    assert len(getattr(parsed, field)) == len(values)
    assert _wire_points(values[:0], 3) == b""
