"""Import a 3D joint-sequence archive (the DexYCB-grasps layout) as one recording per sequence.

Archive: a folder (or its ``.npz`` file) holding

- one ``.npz`` with ``joints`` (N, 21, 3) metres, camera frame, 21-keypoint order;
  ``valid`` (N,) bool; ``seq_first_frame`` (S,) and ``seq_frames`` (S,) integers that
  cut the N frames into S sequences;
- ``index.csv`` beside it, one row a sequence, with at least the columns ``seq`` (0-based
  sequence number), ``subject``, ``side`` (``right``/``left``) and the label column
  (``object`` by default); every column is copied into the recording's ``info.extra``.

Each selected sequence becomes ``{subject}_{object}_{seq:04d}.mcap`` (characters other
than letters, digits, ``.``, ``_`` and ``-`` become ``_``) in this way:

1. Frames whose ``valid`` is false are dropped; timestamps keep the original frame times
   (``(frame - first kept frame) / fps``), so dropped frames inside a sequence leave gaps.
   A valid frame must hold finite, non-degenerate joints (``tracking.ik.valid_frames``: no
   zero-length bones, a palm of non-zero area; an all-zero frame fails) or the import stops
   with an error naming the sequence and frame. A sequence with fewer than ``MIN_FRAMES`` (3)
   valid frames, or whose key postures (step 5) give a one-frame execution, cannot be trained
   on: it stops the import, or is skipped with ``--skip-empty``.
2. Left hands are mirrored, ``x -> -x`` in the camera frame, so that every recording holds
   a right hand for the right-hand model; its 2D keypoints are the projection of the
   mirrored joints (the image flipped about the column ``u = cx``). ``info.extra`` records
   ``side`` (the original) and ``mirrored``.
3. The hand shape is calibrated on the sequence (``tracking.ik.calibrate_shape``) and every
   frame fitted (``tracking.ik.fit_poses``): the ground-truth poses are these fits, the
   ground-truth joints stay the dataset's (mirrored) joints, and ``fit_residual`` is the
   per-frame mean joint distance between the two.
4. 2D keypoints and confidences are simulated from the joints
   (``recorder.importers.shared``: Gaussian pixel noise ``--noise-px``, confidence
   ``exp(-|n|^2 / (8 sigma^2))``, 0 outside the image), seeded per sequence by
   ``(--seed, seq)``.
5. Key postures (start, widest aperture, grasp closure) by the rule of
   ``recorder.importers.keyposture``; one ``Execution`` of the action (the label column's
   value). Labels: every frame carries the action; phase rises piecewise linearly from 0 at
   the start through 0.5 at the widest aperture to 1 at the closure (the same rule as
   training's alignment, ``tracking.alignment.frame_phases``, also where key postures
   coincide; see ``keyposture.grasp_phase``), and stays 1 on the
   frames after it: the hand holds the closed grasp while it lifts the object, which is the
   action's final posture, not free motion.
6. Several cameras (``cameras`` > 1, ``recorder import joints --cameras N``): the data's joints
   are in one camera's frame, which becomes camera 0 (the assumed camera above) and the rig
   frame. The rig is ``DEXYCB_RIG``: cameras 1 .. N-1 with the same intrinsics on a ring about
   the vertical (camera 0's y axis) through the median of the sequence's joints, at camera 0's
   distance, camera ``c`` at azimuth ``360 c / N`` degrees and elevation +20 degrees for odd
   ``c`` (above camera 0's level), -20 for even ones (below) (``tracking.rig.ring_rig``), triggered with camera 0. Each camera's
   keypoints are simulated from the same joints by step 4's model, seeded by ``(--seed, seq,
   c)``; camera 0's are those of a one-camera import. It is a documented geometry, not DexYCB's
   own calibration, which the archive does not hold.
"""

from __future__ import annotations

import csv
import multiprocessing
import re
import zipfile
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handreplay.common.atomic import check_output
from handreplay.common.errors import InputError
from handreplay.common.npz import IMPORT_MEMBER_BYTES, NpzArchive
from handreplay.common.signals import in_worker, stop_workers, worker_signals
from handreplay.formats.recording import HAND_SHAPE_TRUTH, Execution, Recording, SequenceInfo, View
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.importers import keyposture, shared
from handreplay.tracking.camera import Camera
from handreplay.tracking.ik import valid_frames
from handreplay.tracking.rig import ring_rig

REQUIRED_ARRAYS = ("joints", "valid", "seq_first_frame", "seq_frames")
REQUIRED_COLUMNS = ("seq", "subject", "side")
SIDES = ("right", "left")
#: Fewest valid frames of an imported sequence: its key postures start < middle < end need three.
MIN_FRAMES = 3


@dataclass
class JointsArchive:
    """A loaded and checked archive: arrays of the npz and the rows of index.csv by sequence."""

    npz_path: Path
    index_path: Path
    joints: np.ndarray
    valid: np.ndarray
    first: np.ndarray
    frames: np.ndarray
    rows: dict[int, dict[str, str]]
    columns: list[str]

    @property
    def n_sequences(self) -> int:
        return int(self.first.shape[0])

    def sequence(self, seq: int) -> tuple[np.ndarray, np.ndarray]:
        """(joints (F, 21, 3) float64, frame indices (F,)) of the valid frames of sequence ``seq``."""
        lo, n = int(self.first[seq]), int(self.frames[seq])
        keep = np.nonzero(self.valid[lo : lo + n])[0]
        return self.joints[lo + keep].astype(np.float64), keep


@dataclass(frozen=True)
class JointsImportOptions:
    camera: Camera = field(default_factory=Camera)
    noise_px: float = 0.0
    seed: int = 0
    label_column: str = "object"
    fps: float = 30.0
    source: str = "dexycb"
    skip_empty: bool = False
    cameras: int = 1
    """Cameras of the rig (module docstring, step 6); 1: the assumed camera alone."""


DEXYCB_RIG = {"azimuth_deg": "360 c / N", "elevation_deg": "+20 for odd c, -20 for even c",
              "centre": "median of the sequence's joints", "distance": "camera 0's from the centre",
              "intrinsics": "camera 0's"}
"""The documented rig of a multi-camera import (module docstring, step 6), as recorded in ``info.generator``."""


def rig_views(joints: np.ndarray, timestamps_ns: np.ndarray, options: JointsImportOptions, seq: int) -> list[View]:
    """Cameras 1 .. N-1 of the documented rig around ``joints`` (step 6), their keypoints and frame times."""
    n = options.cameras
    if n == 1:
        return []
    c = np.arange(1, n)
    rig = ring_rig(options.camera, np.median(joints.reshape(-1, 3), axis=0), 360.0 * c / n,
                   np.where(c % 2 == 1, 20.0, -20.0))
    return [View(camera, shared.simulate_keypoints(camera.to_camera(joints), options.camera, options.noise_px,
                                                   np.random.default_rng([int(options.seed), int(seq), int(k)])),
                 timestamps_ns.copy())
            for k, camera in enumerate(rig.cameras[1:], start=1)]


def load_archive(path: str | Path, index: str | Path | None = None) -> JointsArchive:
    """Load ``path`` (folder with one .npz and index.csv, or the .npz) and check its layout."""
    npz_path = shared.find_npz(path)
    index_path = Path(index) if index is not None else npz_path.parent / "index.csv"
    arrays = _load_npz(npz_path)
    rows, columns = _load_index(index_path, int(arrays["seq_first_frame"].shape[0]))
    return JointsArchive(npz_path, index_path, arrays["joints"], arrays["valid"], arrays["seq_first_frame"],
                         arrays["seq_frames"], rows, columns)


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    shared.check_npz(path)
    try:
        with NpzArchive(path, what=".npz file", max_member_bytes=IMPORT_MEMBER_BYTES,
                        max_total_bytes=2 * IMPORT_MEMBER_BYTES) as data:  # nothing unchecked is inflated
            missing = [k for k in REQUIRED_ARRAYS if k not in data.files]
            if missing:
                raise InputError(f"npz lacks array(s) {', '.join(missing)}", path)
            arrays = {k: data[k] for k in REQUIRED_ARRAYS}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise InputError(f"not a readable .npz file ({error})", path) from None
    joints, valid = arrays["joints"], arrays["valid"]
    if joints.ndim != 3 or joints.shape[1:] != (21, 3) or not np.issubdtype(joints.dtype, np.floating):
        raise InputError(f"joints must be a float array of shape (N, 21, 3), got {joints.dtype} {joints.shape}", path)
    n = joints.shape[0]
    if valid.shape != (n,):
        raise InputError(f"valid must have shape ({n},) like joints, got {valid.shape}", path)
    if valid.dtype != bool:
        if not np.issubdtype(valid.dtype, np.integer) or not np.all((valid == 0) | (valid == 1)):
            raise InputError(f"valid must be boolean, got {valid.dtype}", path)
        arrays["valid"] = valid.astype(bool)
    first, frames = arrays["seq_first_frame"], arrays["seq_frames"]
    for name, a in (("seq_first_frame", first), ("seq_frames", frames)):
        if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
            raise InputError(f"{name} must be a 1-D integer array, got {a.dtype} {a.shape}", path)
    if first.shape != frames.shape:
        raise InputError(f"seq_first_frame {first.shape} and seq_frames {frames.shape} differ in length", path)
    bad = np.nonzero((first < 0) | (frames < 0) | (first + frames > n))[0]
    if bad.size:
        s = int(bad[0])
        raise InputError(f"sequence {s} (frames {first[s]}..{first[s] + frames[s] - 1}) lies outside the {n} frames", path)
    return arrays


def _load_index(path: Path, n_sequences: int) -> tuple[dict[int, dict[str, str]], list[str]]:
    if not path.is_file():
        raise InputError("index.csv not found (one row a sequence: seq, subject, side, ...)", path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            columns = list(reader.fieldnames or [])
            missing = [c for c in REQUIRED_COLUMNS if c not in columns]
            if missing:
                raise InputError(f"index lacks column(s) {', '.join(missing)} (has: {', '.join(columns) or 'none'})", path)
            rows: dict[int, dict[str, str]] = {}
            for line, row in enumerate(reader, start=2):
                if None in row or any(v is None for v in row.values()):
                    raise InputError(f"line {line}: wrong number of fields", path)
                try:
                    seq = int(row["seq"])
                except ValueError:
                    raise InputError(f"line {line}: seq {row['seq']!r} is not an integer", path) from None
                if not 0 <= seq < n_sequences:
                    raise InputError(f"line {line}: seq {seq} outside the archive's {n_sequences} sequences", path)
                if seq in rows:
                    raise InputError(f"line {line}: seq {seq} listed twice", path)
                side = row["side"].strip().lower()
                if side not in SIDES:
                    raise InputError(f"line {line}: side must be right or left, got {row['side']!r}", path)
                row["side"] = side
                rows[seq] = row
    except UnicodeDecodeError as error:
        raise InputError(f"not a text CSV file ({error})", path) from None
    except csv.Error as error:
        raise InputError(f"malformed CSV ({error})", path) from None
    if not rows:
        raise InputError("index has no sequences", path)
    return rows, columns


def _matches(value: str, wanted: str, column: str) -> bool:
    value_l, wanted_l = value.lower(), wanted.lower()
    if value_l == wanted_l:
        return True
    if column == "subject" and wanted.isdigit():
        digits = re.findall(r"\d+", value)
        return bool(digits) and int(digits[-1]) == int(wanted)
    if column == "object":
        return re.sub(r"^\d+_", "", value_l) == wanted_l
    return False


def select(
    archive: JointsArchive,
    *,
    subjects: Sequence[str] = (),
    objects: Sequence[str] = (),
    sides: Sequence[str] = (),
    limit: int | None = None,
) -> list[int]:
    """Sequence numbers (ascending) that pass every filter; each filter value must match something.

    ``subjects``: exact names or numbers (``3`` matches ``subject-03``); ``objects``: exact
    names or names without their numeric prefix (``mug`` matches ``025_mug``);
    ``sides``: ``right``/``left``. Empty filter = all. ``limit`` keeps the first N.
    """
    chosen = sorted(archive.rows)
    for column, wanted in (("subject", subjects), ("object", objects), ("side", sides)):
        if not wanted:
            continue
        if column not in archive.columns:
            raise InputError(f"cannot filter by {column}: no such column", archive.index_path)
        values = sorted({archive.rows[s][column] for s in archive.rows})
        for w in wanted:
            if not any(_matches(v, w, column) for v in values):
                raise InputError(f"no sequence has {column} {w!r} (available: {', '.join(values)})", archive.index_path)
        chosen = [s for s in chosen if any(_matches(archive.rows[s][column], w, column) for w in wanted)]
    if limit is not None:
        if limit < 1:
            raise InputError(f"--limit must be at least 1, got {limit}")
        chosen = chosen[:limit]
    return chosen


def output_name(row: dict[str, str], seq: int) -> str:
    stem = f"{row['subject']}_{row.get('object', 'seq')}_{seq:04d}"
    return re.sub(r"[^A-Za-z0-9._-]", "_", stem) + ".mcap"


def check_options(options: JointsImportOptions) -> None:
    """InputError for an option no import can use (fps, noise, seed), before any work."""
    shared.check_fps(options.fps)
    shared.check_noise(options.noise_px)
    shared.check_seed(options.seed)


def check_sequences(archive: JointsArchive, seqs: Sequence[int], options: JointsImportOptions) -> list[int]:
    """Raise InputError for a selected sequence that cannot be imported; with ``skip_empty`` drop
    instead those with fewer than ``MIN_FRAMES`` valid frames or a one-frame execution."""
    if options.label_column not in archive.columns:
        raise InputError(
            f"label column {options.label_column!r} not in index (has: {', '.join(archive.columns)})", archive.index_path
        )
    keep = []
    for seq in seqs:
        label = archive.rows[seq][options.label_column].strip()
        if not label or label == "free":
            raise InputError(f"sequence {seq}: label {label!r} in column {options.label_column!r} is not an action name",
                             archive.index_path)
        lo, n = int(archive.first[seq]), int(archive.frames[seq])
        valid = archive.valid[lo : lo + n]
        n_valid = int(valid.sum())
        if n_valid < MIN_FRAMES:
            if options.skip_empty:
                continue
            found = "no valid frames" if n_valid == 0 else f"only {n_valid} valid frame(s), fewer than {MIN_FRAMES}"
            raise InputError(f"sequence {seq} has {found} (use --skip-empty to skip such sequences)", archive.npz_path)
        joints = archive.joints[lo : lo + n][valid].astype(np.float64)  # as sequence() gives them
        if not np.all(np.isfinite(joints)):
            raise InputError(f"sequence {seq} has NaN or infinite joints in valid frames", archive.npz_path)
        degenerate = np.flatnonzero(~valid_frames(joints))
        if degenerate.size:
            frame = int(np.flatnonzero(valid)[degenerate[0]])
            raise InputError(f"sequence {seq} frame {frame} is marked valid but degenerate (coincident joints, "
                             f"e.g. all zeros; {degenerate.size} such frame(s))", archive.npz_path)
        # Training needs an execution of two frames at least; the rule can give start = end on
        # a short sequence. Speed and aperture do not change under mirroring: the raw joints do.
        kept = np.flatnonzero(valid)
        key = keyposture.find_key_postures(joints, (kept - kept[0]) / options.fps)
        if key.end <= key.start:
            if options.skip_empty:
                continue
            raise InputError(f"sequence {seq}: its key postures give a one-frame execution (start = end = frame "
                             f"{int(kept[key.start])}), too short to train on (use --skip-empty to skip such "
                             f"sequences)", archive.npz_path)
        keep.append(seq)
    return keep


def sequence_recording(archive: JointsArchive, seq: int, options: JointsImportOptions) -> Recording:
    """The recording of one sequence (module docstring, steps 1-5)."""
    row = archive.rows[seq]
    joints, kept = archive.sequence(seq)
    if joints.shape[0] == 0:
        raise InputError(f"sequence {seq} has no valid frames", archive.npz_path)
    mirrored = row["side"] == "left"
    if mirrored:
        joints = shared.mirror_x(joints)
    fit = shared.fit_sequence(joints)
    timestamps_ns = shared.frame_timestamps(kept - kept[0], options.fps)
    times = (kept - kept[0]) / options.fps
    key = keyposture.find_key_postures(joints, times)
    action = row[options.label_column].strip()
    T = joints.shape[0]
    keypoints = shared.simulate_keypoints(joints, options.camera, options.noise_px,
                                          shared.sequence_rng(options.seed, seq))
    views = rig_views(joints, timestamps_ns, options, seq)
    info = SequenceInfo(
        subject=row["subject"],
        source=options.source,
        fps=float(options.fps),
        hand_shape=HAND_SHAPE_TRUTH,
        actions=[action],
        executions=[Execution(action, key.start, key.middle, key.end)],
        generator={
            "importer": "recorder import joints",
            "archive": archive.npz_path.name,
            "seq": seq,
            "camera": options.camera.to_dict(),
            "noise_px": options.noise_px,
            "seed": options.seed,
            "confidence_model": shared.CONFIDENCE_MODEL,
            "label_column": options.label_column,
            "mirrored": mirrored,
            "keyposture": {
                "rule": key.rule,
                "speed_window": keyposture.SPEED_WINDOW,
                "aperture_window": keyposture.APERTURE_WINDOW,
                "min_prominence_m_s": keyposture.MIN_PROMINENCE,
                "lift_fraction": keyposture.LIFT_FRACTION,
            },
            "after_closure": "labelled with the action, phase 1",
            "dropped_frames": [int(i) for i in np.setdiff1d(np.arange(int(archive.frames[seq])), kept)],
            **({"cameras": options.cameras, "rig": DEXYCB_RIG} if views else {}),
        },
        extra={
            **{k: str(v) for k, v in row.items()},
            "mirrored": "true" if mirrored else "false",
            "keyposture_rule": key.rule,
            "label_column": options.label_column,
        },
    )
    return Recording(
        views=views,
        keypoints=keypoints,
        timestamps_ns=timestamps_ns,
        camera=options.camera,
        shape=fit.shape,
        poses=fit.poses,
        joints=joints,
        labels=[action] * T,
        phase=keyposture.grasp_phase(T, key),
        fit_residual=fit.residual,
        info=info,
    )


_WORKER: dict[str, object] = {}


def _work(task: tuple[int, str, bool]) -> tuple[int, str, int, int, np.ndarray]:
    seq, out, force = task
    archive: JointsArchive = _WORKER["archive"]  # type: ignore[assignment]
    options: JointsImportOptions = _WORKER["options"]  # type: ignore[assignment]
    recording = sequence_recording(archive, seq, options)
    write_recording(Path(out), recording, overwrite=force)
    dropped = int(archive.frames[seq]) - recording.n_frames
    return seq, out, recording.n_frames, dropped, recording.fit_residual  # type: ignore[return-value]


def _work_in_worker(task: tuple[int, str, bool]) -> tuple[int, str, int, int, np.ndarray]:
    return in_worker(_work, task)


def import_archive(
    archive: JointsArchive,
    seqs: Sequence[int],
    out_dir: str | Path,
    options: JointsImportOptions,
    *,
    force: bool = False,
    jobs: int = 1,
    progress: bool = True,
    on_done: Callable[[int], None] | None = None,
) -> shared.Summary:
    """Import ``seqs`` into ``out_dir``; checks everything (inputs, existing outputs) before writing.

    ``jobs`` > 1 imports sequences in that many processes; the output is the same
    (every sequence depends only on its own data and seed). ``progress``: show it on stderr
    (``shared.progress``: a bar on a terminal, a line every 30 s elsewhere) or not.
    """
    from handreplay.common.progress import progress as progress_display

    out_dir = Path(out_dir)
    check_options(options)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("output must be a folder", out_dir)
    seqs = check_sequences(archive, seqs, options)
    if not seqs:
        raise InputError("no sequences to import", archive.index_path)
    outputs = [out_dir / output_name(archive.rows[s], s) for s in seqs]
    existing = [p for p in outputs if p.exists()]
    if existing and not force:
        raise InputError(f"output exists already (use --force to overwrite); {len(existing)} of the "
                         f"{len(outputs)} output(s) exist", existing[0])
    # Created only now, when every input has been checked: a refused import leaves no empty folder.
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise InputError(f"cannot create the output folder: {error.strerror or error}", out_dir) from None
    for path in outputs:
        check_output(path, overwrite=force, what=".mcap file")
    summary = shared.Summary()
    tasks = [(s, str(p), force) for s, p in zip(seqs, outputs)]
    _WORKER.update(archive=archive, options=options)
    bar = progress_display(len(tasks), "import joints", "seq", show=progress)
    try:
        if jobs > 1:
            # Workers unwind on SIGTERM and ignore SIGINT (shared.signals.worker_signals); interrupted,
            # the parent stops them and waits for them to remove their temporary files, never
            # Pool.terminate (it can hang on a queue lock that a stopped worker held).
            # (A ProcessPoolExecutor: unlike multiprocessing.Pool it does not replace a worker that ended.)
            pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork"), initializer=worker_signals)
            try:
                for result in pool.map(_work_in_worker, tasks):
                    _record(summary, archive, result, bar, on_done)
            except BaseException:
                processes = list(getattr(pool, "_processes", {}).values())
                pool.shutdown(wait=False, cancel_futures=True)
                stop_workers(processes, "an import pool stopped mid-run")
                raise
            pool.shutdown(wait=True)
        else:
            for task in tasks:
                _record(summary, archive, _work(task), bar, on_done)
    finally:
        bar.close()
        _WORKER.clear()
    return summary


def _record(summary: shared.Summary, archive: JointsArchive, result: tuple, bar: object, on_done) -> None:
    seq, out, n, dropped, residual = result
    summary.add(archive.rows[seq]["subject"], n, dropped, residual, Path(out))
    bar.update(1)  # type: ignore[attr-defined]
    if on_done is not None:
        on_done(seq)
