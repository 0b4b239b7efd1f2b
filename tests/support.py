"""Helpers shared by several test files (imported as ``support``; pytest puts tests/ on the path).

Plain functions and classes live here; fixtures that several files use live in ``conftest.py``. No test
module imports another (tests/test_architecture.py holds it), so each one runs, and is read, on its own.
"""

from __future__ import annotations

import csv
import importlib.util
import shutil
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import rerun.chunk as rc
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer

import handreplay.schemas as S
from handreplay.formats import recording_writer as mcap_writer
from handreplay.formats.recording import Execution, Recording, SequenceInfo
from handreplay.formats.recording_io import write_recording
from handreplay.formats.run_file import Run
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import (
    POSE_LOWER,
    POSE_UPPER,
    HandShape,
    default_shape,
    forward_kinematics,
    neutral_pose,
    project_keypoints,
)
from handreplay.tracking.tracker import MODEL_FREE, Decision, Estimate, Observation

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


def one_line_error(capsys: pytest.CaptureFixture[str]) -> str:
    """The CLI's stderr, asserted to be a single line and no traceback."""
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in captured.err
    return err


def rrd_columns(path: Path) -> dict[str, dict[str, list]]:
    """Entity -> column name -> values, rows sorted by frame, row ids dropped."""
    out: dict[str, dict[str, list]] = {}
    for chunk in rc.RrdReader(path).store().stream().to_chunks():
        record_batch = chunk.to_record_batch()
        batch = {
            name: (record_batch.column(i).cast("int64") if name == "time" else record_batch.column(i)).to_pylist()
            for i, name in enumerate(record_batch.schema.names)
            if name != "rerun.controls.RowId"
        }
        # Static rows (no timeline) are kept apart, so each entity's columns stay aligned row by row.
        entity = out.setdefault(chunk.entity_path if "frame" in batch else f"{chunk.entity_path} (static)", {})
        for name, values in batch.items():
            entity.setdefault(name, []).extend(values)
    for entity in out.values():
        if "frame" in entity:
            order = np.argsort(entity["frame"], kind="stable")
            for name in entity:
                entity[name] = [entity[name][i] for i in order]
    return out


def build_wheel(root: Path, tmp_path: Path) -> Path:
    """The wheel of the checkout at ``root``, built (pip, no dependencies) from a copy of its tracked tree.

    Skips the calling test where git or the build backend is missing.
    """
    try:
        tracked = subprocess.run(["git", "-C", str(root), "ls-files", "-co", "--exclude-standard"],
                                 capture_output=True, text=True, check=True, timeout=30).stdout.split()
    except (OSError, subprocess.SubprocessError):
        pytest.skip("needs git to list the tracked files")
    src = tmp_path / "src"
    for name in tracked:
        if (root / name).is_symlink():  # handreplay/NAME -> ../NAME: the links are the package's layout
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            (src / name).symlink_to((root / name).readlink())
        elif (root / name).is_file():
            (src / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / name, src / name)
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(src)],
                         capture_output=True, text=True, timeout=300)
    if out.returncode != 0 and "No matching distribution" in out.stderr:
        pytest.skip("the build backend (setuptools) cannot be installed here")
    assert out.returncode == 0, out.stderr
    (wheel,) = (tmp_path / "dist").glob("handreplay-*.whl")
    return wheel


def random_poses(n: int, seed: int = 0, unit: bool = False, beyond: float = 0.0) -> np.ndarray:
    """(n, 27) poses in view (0.4-0.8 m deep), random quaternions (unit or not), angles uniform within
    the joint limits widened by ``beyond`` radians."""
    rng = np.random.default_rng(seed)
    poses = np.empty((n, 27))
    poses[:, 0:2] = rng.uniform(-0.1, 0.1, (n, 2))
    poses[:, 2] = rng.uniform(0.4, 0.8, n)
    q = rng.normal(size=(n, 4))
    poses[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True) if unit else q
    poses[:, 7:] = rng.uniform(POSE_LOWER[7:] - beyond, POSE_UPPER[7:] + beyond, (n, 20))
    return poses


# --------------------------------------------------------------------------- recordings


def make_recording(T: int = 40, seed: int = 0, *, full: bool = True) -> Recording:
    """A recording with every field set (``full``) or only the required ones."""
    rng = np.random.default_rng(seed)
    keypoints = rng.uniform(0, 600, (T, 21, 3)).astype(np.float32)
    keypoints[..., 2] = rng.uniform(0.1, 1, (T, 21))
    keypoints[3, 5] = [np.nan, np.nan, 0.0]  # missing keypoint: x, y ignored
    keypoints[4, 7, 2] = 0.0
    timestamps = 1_000 + np.arange(T, dtype=np.int64) * 33_333_333
    camera = Camera(fx=600.5, fy=601.25, cx=319.75, cy=241.0, width=640, height=480)
    shape = default_shape().scaled(1.07)
    if not full:
        return Recording(keypoints=keypoints, timestamps_ns=timestamps, camera=camera, shape=shape)
    half = T // 2
    return Recording(
        keypoints=keypoints,
        timestamps_ns=timestamps,
        camera=camera,
        shape=shape,
        poses=rng.normal(size=(T, 27)),
        joints=rng.normal(size=(T, 21, 3)),
        labels=["free"] * half + ["pinch"] * (T - half),
        phase=np.r_[np.full(half, np.nan), np.linspace(0.0, 1.0, T - half)],
        fit_residual=rng.uniform(0, 0.01, T),
        images=[bytes([i % 256]) * (i + 1) for i in range(T)],
        image_format="png",
        info=SequenceInfo(
            subject="s07",
            source="synthetic",
            fps=29.97,
            actions=["pinch", "tripod"],
            executions=[Execution("pinch", half, half + 5, T - 1)],
            generator={"seed": 3, "noise_px": 1.5, "nested": {"b": [1, 2], "a": None}},
            extra={"z": "last", "a": "first"},
        ),
    )


def rewrite_mcap(src: Path, dst: Path, *, drop: tuple[str, ...] = (), schema_of: dict[str, str] | None = None,
                 metadata: dict[str, dict[str, str]] | None = None, drop_messages: int = 0,
                 by_topic: bool = False, chunk_size: int = 1 << 20, **writer_options: object) -> None:
    """Copy an MCAP file record by record, dropping topics or renaming the schema of a topic."""
    schema_of = schema_of or {}
    with open(src, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        summary_schemas = {}
        records = list(reader.iter_messages())
        if by_topic:  # all messages of one topic, then the next: chunks overlap in time
            records.sort(key=lambda r: r[1].topic)
        f.seek(0)
        meta = [(m.name, dict(m.metadata)) for m in NonSeekingReader(f).iter_metadata()]
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD, chunk_size=chunk_size, **writer_options)
        writer.start(library="test")
        channel_ids: dict[str, int] = {}
        for name, data in meta:
            writer.add_metadata(name, (metadata or {}).get(name, data))
        dropped: dict[str, int] = {}
        for schema, channel, message in records:
            if channel.topic in drop:
                continue
            if channel.topic not in channel_ids:
                name = schema_of.get(channel.topic, schema.name)
                key = (name, schema.data)
                if key not in summary_schemas:
                    summary_schemas[key] = writer.register_schema(name, schema.encoding, schema.data)
                channel_ids[channel.topic] = writer.register_channel(
                    channel.topic, channel.message_encoding, summary_schemas[key]
                )
            if channel.topic == S.TOPIC_POSE and dropped.get(channel.topic, 0) < drop_messages:
                dropped[channel.topic] = dropped.get(channel.topic, 0) + 1
                continue
            writer.add_message(channel_ids[channel.topic], message.log_time, message.data, message.publish_time)
        writer.finish()


def write_unvalidated(path: Path, recording: Recording, monkeypatch: pytest.MonkeyPatch) -> None:
    """Write what ``Recording.validate`` would refuse, as a damaged or foreign producer might."""
    with monkeypatch.context() as m:
        m.setattr(Recording, "validate", lambda self: None)
        m.setattr(mcap_writer, "_check_storable", lambda recording: None)
        write_recording(path, recording, annotations=False)


# --------------------------------------------------------------------------- a stand-in tracker


class FakeTracker:
    """A deterministic stand-in for the real trackers: a jittered neutral pose, an action on frames 10-19."""

    def __init__(self, camera: Camera, shape: HandShape, models: Mapping[str, object] | None,
                 rng: np.random.Generator, name: str = "fake", n_particles: int = 1) -> None:
        self.camera, self.shape, self.rng, self.name = camera, shape, rng, name
        self.model_names = (MODEL_FREE, *(models or {}))
        self.t = 0

    def settings(self) -> dict[str, object]:
        return {"fake": True}

    def _estimate(self, observation: Observation) -> Estimate:
        pose = neutral_pose((0.0, 0.0, 0.5))
        pose[7:] += self.rng.normal(0.0, 0.01, 20) + 0.001 * observation.n_visible
        model = self.model_names[1] if len(self.model_names) > 1 and 10 <= self.t < 20 else MODEL_FREE
        previous = self.model_names[1] if len(self.model_names) > 1 and 11 <= self.t < 21 else MODEL_FREE
        evidence = {m: -float(i) for i, m in enumerate(self.model_names)}
        posterior = {m: 1.0 / len(self.model_names) for m in self.model_names}
        self.t += 1
        return Estimate(pose, forward_kinematics(pose, self.shape), project_keypoints(pose, self.camera, self.shape),
                        model, float("nan"), np.zeros(0), Decision(model, previous, "evidence", evidence, posterior))

    def start(self, observation: Observation) -> Estimate:
        return self._estimate(observation)

    def step(self, observation: Observation) -> Estimate:
        return self._estimate(observation)

    def relocate(self, pose: np.ndarray, shape: HandShape | None = None) -> None:
        """The hook ``tracking.supervisor`` needs: the fake keeps its own pose, and takes the shape."""
        if shape is not None:
            self.shape = shape


def fake_make_tracker(name: str, camera: Camera, shape: HandShape, models: Mapping[str, object] | None,
                      rng: np.random.Generator, *, n_particles: int = 1, switching: object = None,
                      pose_prior: object = None) -> FakeTracker:
    """``make_tracker``'s signature, answering with a ``FakeTracker`` whatever the name (conftest's ``fake``)."""
    return FakeTracker(camera, shape, models, rng, name=name, n_particles=n_particles)


def load_fuzz() -> ModuleType:
    """``benchmarks/fuzz.py`` (the fuzzer and its crafting helpers), loaded once per process."""
    name = "handreplay_fuzz"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


# --- processes and temporary files (signal tests) ---------------------------------------------


def temp_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*.tmp"))


def wait_for(condition: object, seconds: float = 60) -> None:
    import time

    end = time.monotonic() + seconds
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < end, "timed out"
        time.sleep(0.05)


def processes_naming(path: Path) -> list[int]:
    """Processes whose command line names ``path`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(path).encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


# --- archives in the DexYCB-grasps layout (importer tests) -------------------------------------


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def grasp_poses(T: int = 30, stop: int = 15, hold: int = 3, widest: int = 8) -> np.ndarray:
    """A right-hand grasp: approach that stops at ``stop``, still for ``hold`` frames, then a lift;
    the fingers open until ``widest`` and close until the stop."""
    t = np.arange(T, dtype=float)
    poses = np.tile(neutral_pose((0.0, 0.0, 0.6)), (T, 1))
    poses[:, 0] = -0.15 + 0.15 * _smoothstep(t / stop)
    poses[:, 2] = 0.75 - 0.15 * _smoothstep(t / stop)
    poses[:, 1] = -0.12 * _smoothstep((t - stop - hold) / (T - 1 - stop - hold))
    flex = np.where(t <= widest, 0.3 * (1 - t / widest), 0.9 * _smoothstep((t - widest) / (stop - widest)))
    for f in range(5):
        poses[:, 7 + 4 * f + 1 : 7 + 4 * f + 4] = flex[:, None] * (0.5 if f == 0 else 1.0)
    return poses


def make_archive(folder: Path, sequences: list[dict], *, drop_columns: tuple[str, ...] = ()) -> Path:
    """Write an archive in the DexYCB-grasps layout: sequences have joints, valid, subject, side, object."""
    folder.mkdir(parents=True, exist_ok=True)
    joints = np.concatenate([s["joints"] for s in sequences]).astype(np.float32)
    valid = np.concatenate([s.get("valid", np.ones(len(s["joints"]), bool)) for s in sequences])
    frames = np.array([len(s["joints"]) for s in sequences])
    first = np.concatenate([[0], np.cumsum(frames)[:-1]])
    np.savez_compressed(folder / "grasps.npz", joints=joints, valid=valid, seq_first_frame=first, seq_frames=frames)
    columns = [c for c in ("seq", "subject", "side", "object", "source_id", "first_frame", "frames", "valid_frames")
               if c not in drop_columns]
    with open(folder / "index.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for i, s in enumerate(sequences):
            values = {"seq": i, "subject": s["subject"], "side": s["side"], "object": s["object"],
                      "source_id": f"take_{i}", "first_frame": first[i], "frames": frames[i],
                      "valid_frames": int(valid[first[i] : first[i] + frames[i]].sum())}
            writer.writerow([values[c] for c in columns])
    return folder


def right_and_left(T: int = 24) -> tuple[np.ndarray, np.ndarray]:
    right = forward_kinematics(grasp_poses(T, stop=T // 2, hold=2, widest=T // 4), default_shape())
    from handreplay.recorder.importers import shared

    return right, shared.mirror_x(right)


def tiny_run(labels: list[str]) -> tuple[Recording, Run]:
    """A 4-frame recording and a run whose joints are the truth moved by 3-4-0 mm (5 mm)."""
    T = len(labels)
    rng = np.random.default_rng(0)
    joints = rng.normal(0.0, 0.03, (T, 21, 3)) + [0.0, 0.0, 0.5]
    camera = Camera()
    keypoints = np.concatenate([camera.project(joints), np.ones((T, 21, 1))], axis=2).astype("<f4")
    keypoints[0, 20, 2] = 0.0  # missing in the recording: not an occluded keypoint
    poses = np.zeros((T, 27))
    recording = Recording(keypoints, np.arange(T, dtype=np.int64) * 33_000_000, camera, default_shape(),
                          poses=poses, joints=joints, labels=labels)
    estimate = joints + [0.003, 0.004, 0.0]
    hidden = np.zeros((T, 21), dtype=bool)
    hidden[1, 5:9] = True  # the spec hid the index finger in frame 1
    hidden[0, 20] = True
    est_poses = poses.copy()
    est_poses[:, 7] = np.radians(2.0)  # 2 degrees off on 1 of 20 angles
    decisions = ["free", "a", "a", "free"][:T]
    run = Run(path=Path("tiny.run.mcap"), lineage={"run_id": "0" * 16, "tracker": "lm", "seed": 0,
                                                    "occlusion": {"spec": "x", "drop": 0.0}, "input": {}},
              summary={}, model_names=("free", "a"), frames=np.arange(T), timestamps_ns=np.arange(T),
              poses=est_poses, joints=estimate, keypoints=camera.project(estimate), hidden=hidden,
              models=decisions, phases=np.full(T, np.nan), decisions=decisions, reasons=["evidence"] * T,
              log_evidence=np.zeros((T, 2)), posterior=np.full((T, 2), 0.5), compute_seconds=np.full(T, 0.01))
    return recording, run
