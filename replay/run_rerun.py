"""Log a tracker run to Rerun, on the recording's ``frame`` and ``time`` timelines.

Entities, added to the recording's own (``replay.rerun_log``):

- ``world/camera/estimate`` (blue skeleton), ``world/camera/ground_truth`` (yellow, the
  true joints projected) and ``world/camera/occluded`` (grey points where the recording saw
  a keypoint that the run's occlusion hid from the tracker), over the observed keypoints
  and the image.
- ``world/tracker/joints`` (skeleton) and ``world/tracker/hand`` (a capsule per bone) in 3D
  beside ``world/ground_truth/joints``; ``world/tracker/particles``: each particle's palm
  centre, coloured by model, its radius growing with its weight.
- ``latent/space``: a 2D view of phase (x) against the first latent coordinate (y) of the
  action particles (pf) or of each action's fit (lm); ``latent/a{i}`` and ``tracker/phase`` series.
- ``posterior/<model>``, ``evidence/<model>`` series; ``decisions`` text log (every switch);
  ``tracker/model_id``, ``tracker/ess``; ``error/*`` series when ground truth exists;
  ``perf/step_ms`` when timings are recorded.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from handreplay.recorder.atomic import atomic_path
from handreplay.recorder.errors import InputError
from handreplay.recorder.mcap_io import RecordingReader
from handreplay.replay.evaluate import locate_recording
from handreplay.replay.run_io import iter_run_frames, read_run

from handreplay.replay.rerun_log import (
    BLOCK_FRAMES,
    CLASS_ESTIMATE,
    CLASS_TRUTH,
    log_block,
    log_static_scene,
    open_stream,
    timeline_columns,
)
from handreplay.replay.runner import FrameResult, frame_result
from handreplay.schemas import SKELETON_EDGES
from handreplay.tracking.camera import Camera
from handreplay.tracking.rotations import quat_from_z

_PALETTE = np.array([
    [160, 160, 160], [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [188, 189, 34], [23, 190, 207],
], dtype=np.uint8)
"""Model colours: free is grey, then the actions in order."""
_ESTIMATE_COLOR = np.array([60, 140, 255, 255], dtype=np.uint8)
_TRUTH_COLOR = np.array([255, 215, 0, 255], dtype=np.uint8)
_OCCLUDED_COLOR = np.array([150, 150, 150, 255], dtype=np.uint8)
_BONES = np.array(SKELETON_EDGES)
_SERIES_COLORS = {
    "error/mpjpe_mm": [214, 39, 40], "error/wrist_aligned_mm": [255, 127, 14], "error/pixels": [31, 119, 180],
    "tracker/phase": [44, 160, 44], "tracker/model_id": [148, 103, 189], "tracker/ess": [140, 86, 75],
}
_BONE_RADIUS = 0.006


def model_colors(ids: np.ndarray) -> np.ndarray:
    """RGB colours (..., 3) of model ids (0 free, k the k-th action)."""
    return _PALETTE[np.asarray(ids) % len(_PALETTE)]


def run_blueprint(model_names: Sequence[str], has_truth: bool) -> rrb.Blueprint:
    """Camera and 3D views on top; latent space, model posterior, evidence and error in the middle;
    the decision log and tracker series below."""
    middle = [
        rrb.Spatial2DView(name="phase vs latent a1", origin="latent/space"),
        rrb.TimeSeriesView(name="model posterior", origin="posterior"),
        rrb.TimeSeriesView(name="log-evidence", origin="evidence"),
    ]
    if has_truth:
        middle.append(rrb.TimeSeriesView(name="error", origin="error"))
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(name="camera", origin="world/camera", defaults=[rr.Points2D.from_fields(show_labels=False)]),
                rrb.Spatial3DView(name="3D", origin="world", defaults=[rr.Points3D.from_fields(show_labels=False)],
                                  eye_controls=rrb.EyeControls3D(position=(0.25, -0.25, 0.1), look_target=(0.0, 0.0, 0.45),
                                                                 eye_up=(0.0, -1.0, 0.0),
                                                                 tracking_entity="world/tracker/joints")),
            ),
            rrb.Horizontal(*middle),
            rrb.Horizontal(
                rrb.TextLogView(name="decisions", origin="decisions"),
                rrb.TimeSeriesView(name="tracker", origin="tracker"),
                rrb.TextLogView(name="labels", origin="status/label"),
            ),
            row_shares=[3, 2, 1],
        ),
        collapse_panels=True,
    )


class RerunRunLogger:
    """Buffers run frames and logs them in blocks with ``send_columns``; call ``close`` at the end."""

    def __init__(self, stream: rr.RecordingStream, camera: Camera, model_names: Sequence[str], *,
                 image_format: str = "jpeg", timings: bool = True, block_frames: int = BLOCK_FRAMES,
                 t0_ns: int | None = None) -> None:
        """``t0_ns``: the timestamp of time 0, the recording's first frame (so runs of a frame range line up
        with ``replay view`` of the whole recording); default: the first frame logged."""
        self.stream = stream
        self.camera = camera
        self.model_names = tuple(model_names)
        self._media_type = f"image/{image_format}"
        self._timings = timings
        self._block_frames = block_frames
        self._block: list[FrameResult] = []
        self._t0: int | None = t0_ns
        self._last_label: str | None = None
        log_static_scene(stream, camera)
        for i, name in enumerate(self.model_names):
            color = model_colors(np.array(i)).tolist()
            for prefix in ("posterior", "evidence"):
                stream.log(f"{prefix}/{name}", rr.SeriesLines(colors=[color], names=[name]), static=True)
        for entity, color in _SERIES_COLORS.items():
            stream.log(entity, rr.SeriesLines(colors=[color], names=[entity.rsplit("/", 1)[1]]), static=True)

    def add(self, result: FrameResult) -> None:
        self._block.append(result)
        if len(self._block) >= self._block_frames:
            self._flush()

    def close(self) -> None:
        self._flush()

    def _flush(self) -> None:
        if not self._block:
            return
        block, self._block = self._block, []
        if self._t0 is None:
            self._t0 = block[0].frame.timestamp_ns
        self._last_label = log_block(self.stream, [r.frame for r in block], self._t0, self._last_label,
                                     self._media_type)
        _BlockLogger(self, block).log()


class _BlockLogger:
    """Logs one block of run frames (the columns of ``RerunRunLogger``)."""

    def __init__(self, owner: RerunRunLogger, block: list[FrameResult]) -> None:
        self.o = owner
        self.block = block
        self.index = np.array([r.frame.index for r in block], dtype=np.int64)
        assert owner._t0 is not None
        self.seconds = np.array([(r.frame.timestamp_ns - owner._t0) * 1e-9 for r in block])

    def times(self, rows: Sequence[int] | slice = slice(None)) -> list[rr.TimeColumn]:
        return timeline_columns(self.index, self.seconds, rows)

    def send(self, entity: str, columns: object, rows: Sequence[int] | slice = slice(None)) -> None:
        self.o.stream.send_columns(entity, indexes=self.times(rows), columns=columns)

    def scalars(self, entity: str, values: Sequence[float | None]) -> None:
        rows = [i for i, v in enumerate(values) if v is not None and np.isfinite(v)]
        if rows:
            self.send(entity, rr.Scalars.columns(scalars=np.array([values[i] for i in rows], dtype=float)), rows)

    def skeleton2d(self, entity: str, points: np.ndarray, color: np.ndarray, class_id: int,
                   rows: Sequence[int] | slice = slice(None)) -> None:
        n = len(points)
        self.send(entity, rr.Points2D.columns(
            positions=points.reshape(-1, 2), keypoint_ids=np.tile(np.arange(21), n),
            class_ids=np.full(21 * n, class_id, dtype=np.uint16), colors=np.tile(color, (21 * n, 1)),
            radii=np.full(21 * n, 2.5, dtype=np.float32)).partition(np.full(n, 21)), rows)

    def log(self) -> None:
        b = self.block
        est = [r.estimate for r in b]
        self.skeleton2d("world/camera/estimate", np.stack([e.keypoints for e in est]), _ESTIMATE_COLOR, CLASS_ESTIMATE)
        self._truth()
        self._occluded()
        joints = np.stack([e.joints for e in est])
        self.send("world/tracker/joints", rr.Points3D.columns(
            positions=joints.reshape(-1, 3), keypoint_ids=np.tile(np.arange(21), len(b)),
            class_ids=np.full(21 * len(b), CLASS_ESTIMATE, dtype=np.uint16),
            colors=np.tile(_ESTIMATE_COLOR, (21 * len(b), 1)),
            radii=np.full(21 * len(b), 0.004, dtype=np.float32)).partition(np.full(len(b), 21)))
        self._capsules(joints)
        self._particles()
        self._latent()
        self._decisions()

    def _truth(self) -> None:
        rows = [i for i, r in enumerate(self.block) if r.frame.joints is not None]
        if rows:
            uv = np.stack([self.o.camera.project(self.block[i].frame.joints) for i in rows])
            self.skeleton2d("world/camera/ground_truth", uv, _TRUTH_COLOR, CLASS_TRUTH, rows)
            self.scalars("error/mpjpe_mm", [r.error_mm for r in self.block])
            self.scalars("error/wrist_aligned_mm", [r.aligned_error_mm for r in self.block])
        self.scalars("error/pixels", [r.pixel_error for r in self.block])

    def _occluded(self) -> None:
        points, lengths = [], []
        for r in self.block:
            seen = r.occluded & (r.frame.keypoints[:, 2] > 0)
            points.append(r.frame.keypoints[seen, :2])
            lengths.append(int(seen.sum()))
        if sum(lengths):
            pts = np.concatenate(points).astype(float)
            self.send("world/camera/occluded", rr.Points2D.columns(
                positions=pts, colors=np.tile(_OCCLUDED_COLOR, (len(pts), 1)),
                radii=np.full(len(pts), 4.0, dtype=np.float32)).partition(lengths))

    def _capsules(self, joints: np.ndarray) -> None:
        start = joints[:, _BONES[:, 0]].reshape(-1, 3)
        vec = (joints[:, _BONES[:, 1]] - joints[:, _BONES[:, 0]]).reshape(-1, 3)
        q = quat_from_z(vec)  # [w, x, y, z]; Rerun wants [x, y, z, w]
        self.send("world/tracker/hand", rr.Capsules3D.columns(
            lengths=np.linalg.norm(vec, axis=1), radii=np.full(len(vec), _BONE_RADIUS, dtype=np.float32),
            translations=start, quaternions=np.concatenate([q[:, 1:], q[:, :1]], axis=1),
            colors=np.tile(_ESTIMATE_COLOR, (len(vec), 1))).partition(np.full(len(joints), len(_BONES))))

    def _particles(self) -> None:
        rows = [i for i, r in enumerate(self.block) if r.estimate.particles is not None]
        if not rows:
            return
        # At the precision the run file stores (float32), so `replay view RUN.mcap` logs the same values.
        clouds = [self.block[i].estimate.particles for i in rows]
        pos = np.concatenate([c.poses[:, :3].astype(np.float32) for c in clouds]).astype(float)
        w = np.concatenate([c.weights.astype(np.float32) * len(c.weights) for c in clouds])
        ids = np.concatenate([c.model_ids for c in clouds])
        # Radius grows with the square root of the weight relative to uniform, so a few heavy
        # particles stand out without drowning the rest of the cloud.
        radii = (0.0015 * np.sqrt(np.clip(w, 0.05, 50.0))).astype(np.float32)
        self.send("world/tracker/particles", rr.Points3D.columns(
            positions=pos, colors=model_colors(ids), radii=radii).partition([len(c.weights) for c in clouds]), rows)
        self.scalars("tracker/ess", [self.block[i].estimate.particles.ess if i in rows else None
                                     for i in range(len(self.block))])

    def _latent_points(self, r: FrameResult) -> tuple[np.ndarray, np.ndarray]:
        """(phase, a1) points and model ids of a frame: action particles, or each action's fit."""
        e = r.estimate
        if e.particles is not None:
            c = e.particles
            act = c.model_ids > 0
            a1 = c.latents[act, 0] if c.latents.shape[1] else np.zeros(int(act.sum()))
            return np.stack([c.phases[act], a1], axis=1), c.model_ids[act]
        pts, ids = [], []
        for k, name in enumerate(self.o.model_names[1:], start=1):
            fit = (e.fits or {}).get(name)
            if fit is not None and np.isfinite(fit.phase):
                pts.append([fit.phase, fit.latent[0] if len(fit.latent) else 0.0])
                ids.append(k)
        return np.array(pts, dtype=float).reshape(-1, 2), np.array(ids, dtype=np.int64)

    def _latent(self) -> None:
        pts, ids = zip(*(self._latent_points(r) for r in self.block))
        lengths = [len(p) for p in pts]
        if sum(lengths):
            self.send("latent/space", rr.Points2D.columns(
                positions=np.concatenate(pts), colors=model_colors(np.concatenate(ids)),
                radii=np.full(sum(lengths), 0.01, dtype=np.float32)).partition(lengths))
        self.scalars("tracker/phase", [r.estimate.phase for r in self.block])
        q = max((len(r.estimate.latent) for r in self.block), default=0)
        for i in range(q):
            self.scalars(f"latent/a{i + 1}", [r.estimate.latent[i] if len(r.estimate.latent) > i else None
                                              for r in self.block])
        if self.o._timings:
            self.scalars("perf/step_ms", [1000.0 * r.compute_seconds for r in self.block])

    def _decisions(self) -> None:
        names = self.o.model_names
        for k, name in enumerate(names):
            self.scalars(f"posterior/{name}", [r.estimate.decision.posterior[name] for r in self.block])
            self.scalars(f"evidence/{name}", [r.estimate.decision.log_evidence[name] for r in self.block])
        self.scalars("tracker/model_id", [float(names.index(r.estimate.decision.model)) for r in self.block])
        for i, r in enumerate(self.block):
            d = r.estimate.decision
            if not d.switched:
                continue
            self.o.stream.set_time("frame", sequence=int(self.index[i]))
            self.o.stream.set_time("time", duration=float(self.seconds[i]))
            level = "INFO" if d.model != "free" else "DEBUG"
            self.o.stream.log("decisions", rr.TextLog(
                f"frame {self.index[i]}: {d.previous} -> {d.model} ({d.reason}; posterior {d.posterior[d.model]:.2f})",
                level=level))


def write_run_rrd(run_path: str | os.PathLike[str], out: str | os.PathLike[str], *, recordings_dir: Path | None = None,
                  overwrite: bool = False) -> int:
    """Render a finished run file to an .rrd, without rerunning the tracker; returns the frames logged.

    The recording comes from the run's lineage (its sha256 checked; ``recordings_dir`` is searched first
    by file name). The log is what ``replay run`` wrote beside the run file: the same entities, values,
    recording id and blueprint (with the particle clouds only where the run file kept them)."""
    run_path = Path(run_path)
    run = read_run(run_path)
    recording_path = locate_recording(run, recordings_dir)
    count = 0
    with RecordingReader(recording_path) as reader:
        stream = open_stream(str(run.lineage["run_id"]))
        with atomic_path(out, overwrite=overwrite, what=".rrd file", inputs=[run_path, recording_path]) as tmp:
            stream.set_sinks(rr.FileSink(str(tmp)), default_blueprint=run_blueprint(run.model_names, reader.has_joints))
            logger = RerunRunLogger(stream, reader.camera, run.model_names, image_format=reader.image_format,
                                    timings=bool(run.lineage.get("timings", True)), t0_ns=reader.start_ns)
            frames = reader.frames()
            for step in iter_run_frames(run_path):
                frame = next(f for f in frames if f.index >= step.frame)
                if frame.index != step.frame:
                    raise InputError(f"run frame {step.frame} is not in recording {recording_path}", run_path)
                # What the occlusion hid is what the tracker missed although the recording saw it.
                occluded = step.hidden & (frame.keypoints[:, 2] > 0)
                logger.add(frame_result(frame, step.estimate, step.hidden, occluded, step.compute_seconds,
                                        reader.camera.project))
                count += 1
            logger.close()
            stream.flush()
            stream.disconnect()
    return count
