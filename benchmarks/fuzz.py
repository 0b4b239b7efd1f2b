"""Hostile input and faults: damaged and crafted files, hostile disks, races and signals against every command.

Run from the repository root: ``python benchmarks/fuzz.py --cases 2000 --class-cases 8 --seed 1``.
Prints, per class of issue 14, the cases tried, the reader and command calls, how many succeeded,
how many ended in a clean error (exit 1 or 2, or ``InputError``), the failures (each with the seed
and case that reproduce it), and how many ``replay recover`` calls salvaged something.
``tests/test_fuzz.py`` runs a short, fixed slice.

Classes (``CLASSES``):

- random damage: a sample (a small synthetic recording, a run of it, a priors file) truncated,
  bit-flipped, spliced with another, overwritten, shortened or repeated;
- crafted values: NaN, inf, huge values, wrong shapes, missing topics, wrong schema names, broken
  metadata and run lineage, pickled priors;
- hostile values (issue 23): valid containers whose values no writer of ours writes: cameras of focal
  length 0, NaN or 1e30, distortion, empty images, frame rates NaN/0/negative, executions backwards or
  of undeclared actions, labels of undeclared actions, phases of 5, bones of 1e30 m, visible keypoints at
  1e30 px, NaN ground truth, JSON metadata 100 000 levels deep, priors with a singular sigma2 or
  covariance or metadata of the wrong types, runs of another format or a future version, runs with
  duplicated frames: every reader and command that decodes them must refuse (success is a silent
  misread, or a NaN run);
- declared sizes: statistics announcing up to 2^64 messages, zstd chunks of 64 MB of zeros that
  declare more than the cap or far less than they hold, priors members declaring huge arrays,
  encrypted or unknown-method members, a zip bomb (peak memory may not grow by ``MEMORY_MB``);
- schema content: a topic's embedded schema with our name and two fields' numbers swapped (every
  command that decodes the recording must refuse: success is a silent misread), or damaged bytes;
- forged manifests: dataset stores naming paths outside the root (every dataset command refuses);
- non-regular files: a FIFO, a socket, devices, a folder as input (refused at once);
- full and read-only outputs: every writing command onto a read-only bind mount and small
  tmpfs mounts (root only): one line naming the output, or a complete output, never a temp file;
- concurrent outputs: two commands writing one output at once: one writes it, the other says so;
- signals: SIGINT or SIGTERM at a random moment: exit 130/143 with one line, nothing left behind.

Every target (reader or in-process CLI ``main``) must return or exit 0-3, print at most one error
line and no traceback, raise nothing but ``InputError`` (readers) or ``SystemExit`` (CLIs), finish
within the time limit, leave no temporary file behind and never change an existing output
without ``--force``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import signal
import sys
import time
import traceback
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import handreplay.schemas as S
from handreplay.common.errors import InputError
from handreplay.formats import recording_writer as mcap_writer
from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording import Recording
from handreplay.formats.recording_io import (
    RecordingReader,
    read_recording,
    recover_recording,
    write_recording,
)
from handreplay.recorder.cli import main as recorder_main
from handreplay.recorder.synth.generator import generate_sequence, make_subjects
from handreplay.recorder.synth.rig import with_cameras
from handreplay.replay.cli import main as replay_main

CASE_SECONDS = 20.0
"""A target that takes longer than this on a small file counts as a hang."""
MEMORY_MB = 400
"""A case whose calls raise the process's peak memory by more than this took a declared size on trust."""
CLASSES = ("random damage", "crafted values", "hostile values", "declared sizes", "schema content", "forged manifests",
           "non-regular files", "full and read-only outputs", "concurrent outputs", "signals")
"""The classes of hostile input, as issue 14 names them; ``fuzz(classes=...)`` picks some."""
MUTATIONS = ("truncate", "flip", "splice", "overwrite", "delete", "repeat")


class Hang(BaseException):
    """Raised by the alarm: a BaseException, so that no ``except Exception`` swallows it."""


@dataclass
class Counts:
    """One class of hostile input: cases tried, calls made and how they ended."""

    cases: int = 0
    calls: int = 0
    ok: int = 0
    clean_errors: int = 0
    failures: int = 0


@dataclass
class Tally:
    cases: int = 0
    calls: int = 0
    ok: int = 0
    clean_errors: int = 0
    recoveries: int = 0
    failures: list[str] = field(default_factory=list)
    per_class: dict[str, Counts] = field(default_factory=dict)
    current: str = "random damage"

    def of(self, name: str) -> Counts:
        return self.per_class.setdefault(name, Counts())

    def case(self) -> None:
        self.cases += 1
        self.of(self.current).cases += 1

    def outcome(self, kind: str, failure: str | None = None) -> None:
        """One call ended: ``kind`` is "ok", "clean" or "failure" (with its description)."""
        counts = self.of(self.current)
        self.calls += 1
        counts.calls += 1
        if kind == "ok":
            self.ok += 1
            counts.ok += 1
        elif kind == "clean":
            self.clean_errors += 1
            counts.clean_errors += 1
        else:
            counts.failures += 1
            self.failures.append(f"[{self.current}] {failure}")

    def failure(self, description: str) -> None:
        """A failure that is no call's (temporary files left, an output changed)."""
        self.of(self.current).failures += 1
        self.failures.append(f"[{self.current}] {description}")


@dataclass(frozen=True)
class Sample:
    """A file to damage, and what kind of file it is."""

    name: str
    kind: str  # "recording", "run" or "priors"
    data: bytes


# --- samples ---------------------------------------------------------------------------------


def small_recording(frames_per_action: int = 3) -> Recording:
    """A short synthetic recording with enough executions of one action to train on."""
    subject = make_subjects(5, 1)[0]
    return generate_sequence(subject, ("precision_pinch",), executions_per_action=frames_per_action)


def make_samples(folder: Path) -> list[Sample]:
    """A recording (several small chunks), a run of it, and a priors file trained on copies of it."""
    recording = folder / "sample.mcap"
    write_recording(recording, small_recording(), chunk_size=8192)
    samples = [Sample("recording", "recording", recording.read_bytes())]
    rig = folder / "sample-rig.mcap"  # three cameras: the per-camera topics and /tf (schemas/TOPICS.md "Cameras")
    write_recording(rig, with_cameras(small_recording(1), 3, seed=5, subject=0), chunk_size=8192)
    samples.append(Sample("rig", "recording", rig.read_bytes()))
    priors = Path(__file__).resolve().parent.parent / "recordings" / "priors.npz"
    samples.append(Sample("priors", "priors", priors.read_bytes()))
    run = folder / "sample-run.mcap"
    with _quiet():
        made = replay_main(["run", str(recording), "--frames", "0:12", "--particles", "16", "--out", str(run),
                            "--no-rrd", "--no-timings"]) == 0
    if made:
        samples.append(Sample("run", "run", run.read_bytes()))
    return samples


def _unvalidated(path: Path, recording: Recording) -> None:
    """Write what ``Recording.validate`` would refuse, as a buggy or foreign producer might."""
    saved = Recording.validate, mcap_writer._check_storable
    Recording.validate = lambda self: None  # type: ignore[method-assign]
    mcap_writer._check_storable = lambda recording: None  # type: ignore[assignment]
    try:
        write_recording(path, recording, annotations=False, overwrite=True)
    finally:
        Recording.validate, mcap_writer._check_storable = saved  # type: ignore[method-assign]


def rewrite(source: bytes, path: Path, *, drop: str | None = None, schema: tuple[str, str] | None = None,
             metadata: tuple[str, str, str] | None = None, schema_data: tuple[str, bytes] | None = None,
             message_data: tuple[str, bytes] | None = None,
             message_edit: tuple[str, int, Callable[[bytes], bytes]] | None = None) -> None:
    """Copy an MCAP file, dropping a topic, renaming a topic's schema, replacing a topic's schema data
    (``schema_data``: topic, FileDescriptorSet bytes) or its messages' data (``message_data``), editing
    one of its messages (``message_edit``: topic, index, new data from old), or setting a metadata value."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    reader = make_reader(io.BytesIO(source), validate_crcs=True)
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=8192)
        writer.start(profile="", library="fuzz")
        for record in reader.iter_metadata():
            values = dict(record.metadata)
            if metadata is not None and record.name == metadata[0]:
                values[metadata[1]] = metadata[2]
            writer.add_metadata(record.name, values)
        channels: dict[int, int] = {}
        seen = 0
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == drop:
                continue
            if channel.id not in channels:
                name = schema[1] if schema is not None and channel.topic == schema[0] else _schema.name
                data = schema_data[1] if schema_data is not None and channel.topic == schema_data[0] else _schema.data
                sid = writer.register_schema(name, _schema.encoding, data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            data = message_data[1] if message_data is not None and channel.topic == message_data[0] else message.data
            if message_edit is not None and channel.topic == message_edit[0]:
                data = message_edit[2](data) if seen == message_edit[1] else data
                seen += 1
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time, message.sequence)
        writer.finish()


def _npz(path: Path, arrays: dict[str, np.ndarray], *, allow_pickle: bool = False) -> None:
    with zipfile.ZipFile(path, "w") as archive:
        for key, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, array, allow_pickle=allow_pickle)
            archive.writestr(f"{key}.npy", member.getvalue())


# --- crafting: declared sizes, schema content, hostile archives (tests/test_hostile.py uses these) --------


def rewrite_summary(data: bytes, edit: Callable[[list[Any]], None]) -> bytes:
    """An MCAP file's bytes with its summary records edited in place by ``edit(records)``.

    The summary is re-serialised and the footer rewritten (summary CRC 0: "not computed", which
    the readers accept), so the records can claim anything the data section does not hold.
    """
    from mcap.data_stream import RecordBuilder
    from mcap.records import Footer

    from handreplay.common import mcap_file as F

    size = len(data)
    foot = F.parse_footer(data[:8], data[size - 37:], size, "crafted")
    records = [F.parse_record(op, body, "crafted")
               for _at, op, body in F.iter_framed(data[foot.summary_start:foot.footer_start], "crafted")]
    records = [r for r in records if r is not None]
    edit(records)
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    footer = RecordBuilder()
    Footer(foot.summary_start, 0, 0).write(footer)
    return data[:foot.summary_start] + builder.end() + footer.end() + F.MAGIC


def declare_messages(data: bytes, topic: str, count: int) -> bytes:
    """The file with its statistics declaring ``count`` messages on ``topic`` (and in all)."""
    from mcap.records import Channel, Statistics

    def edit(records: list[Any]) -> None:
        channel = next(r for r in records if isinstance(r, Channel) and r.topic == topic)
        stats = next(r for r in records if isinstance(r, Statistics))
        stats.message_count += count - stats.channel_message_counts.get(channel.id, 0)
        stats.channel_message_counts[channel.id] = count

    return rewrite_summary(data, edit)


def zero_bomb(size: int, *, content_size: bool) -> bytes:
    """zstd of ``size`` zero bytes, made in 1 MiB steps (never holding them)."""
    import zstandard

    params = zstandard.ZstdCompressionParameters.from_level(3, write_content_size=content_size)
    compressor = zstandard.ZstdCompressor(compression_params=params).compressobj(size=size if content_size else -1)
    step = bytes(1 << 20)
    out = [compressor.compress(step) for _ in range(size >> 20)]
    out.append(compressor.compress(bytes(size % (1 << 20))))
    return b"".join(out) + compressor.flush()


def bomb_recording(path: Path, recording: Recording, *, expands_to: int, declared: int, content_size: bool,
                   topic: str = "/foreign/blob") -> None:
    """``recording`` plus one chunk on ``topic`` whose zstd data expands to ``expands_to`` bytes and which
    declares ``declared`` uncompressed bytes (the mcap writer's compressor swapped for the bomb)."""
    import mcap.writer as mcap_writer_module
    import zstandard
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.writer import CompressionType, Writer

    source = io.BytesIO()
    write_recording(path, recording, chunk_size=4096, overwrite=True)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = list(reader.iter_messages(log_time_order=False))
    marker = b"BOMB" * 8
    bomb = zero_bomb(expands_to, content_size=content_size)

    class Bombing:
        @staticmethod
        def compress(data: bytes) -> bytes:
            return bomb if marker in data else zstandard.compress(data)

    def chunk(**fields: Any) -> Chunk:
        if fields["data"] is bomb:
            fields["uncompressed_size"] = declared
        return Chunk(**fields)

    saved = mcap_writer_module.zstandard, mcap_writer_module.Chunk
    mcap_writer_module.zstandard, mcap_writer_module.Chunk = Bombing, chunk  # type: ignore[assignment]
    try:
        writer = Writer(source, chunk_size=4096, compression=CompressionType.ZSTD)
        writer.start(library="fuzz")
        for name, values in meta:
            writer.add_metadata(name, values)
        ids: dict[str, int] = {}
        for schema, channel, message in messages:
            if channel.topic not in ids:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            writer.add_message(ids[channel.topic], message.log_time, message.data, message.publish_time)
        writer.flush()
        blob = writer.register_channel(topic, "raw", 0)
        last = messages[-1][2].log_time
        writer.add_message(blob, last, marker, last)
        writer.finish()
    finally:
        mcap_writer_module.zstandard, mcap_writer_module.Chunk = saved  # type: ignore[assignment]
    path.write_bytes(source.getvalue())


def swapped_schema(name: str, a: str, b: str) -> bytes:
    """Our FileDescriptorSet of message ``name`` with the field numbers of fields ``a`` and ``b`` swapped."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet
    from mcap_protobuf.schema import build_file_descriptor_set

    from handreplay.schemas.messages import MESSAGE_TYPES

    fds = FileDescriptorSet.FromString(build_file_descriptor_set(MESSAGE_TYPES[name]).SerializeToString())
    short = name.rsplit(".", 1)[1]
    message = next(m for f in fds.file for m in f.message_type if m.name == short)
    fa = next(f for f in message.field if f.name == a)
    fb = next(f for f in message.field if f.name == b)
    fa.number, fb.number = fb.number, fa.number
    return fds.SerializeToString()


def npz_bytes(members: list[tuple[str, bytes]], *, deflate: bool = True) -> bytes:
    """A zip archive of raw members (name, bytes), as numpy writes .npz files."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED) as archive:
        for name, data in members:
            archive.writestr(name, data)
    return buffer.getvalue()


def npy_bytes(array: np.ndarray) -> bytes:
    member = io.BytesIO()
    np.lib.format.write_array(member, array, allow_pickle=False)
    return member.getvalue()


def npy_header(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    """A .npy header (magic included) declaring ``shape``, with no data after it."""
    member = io.BytesIO()
    np.lib.format.write_array_header_1_0(member, {"descr": dtype, "fortran_order": False, "shape": shape})
    return member.getvalue()


def _patch_zip_members(data: bytes, name: str, *, flags: int | None = None, method: int | None = None) -> bytes:
    """Set the general-purpose flags or the compression method of member ``name`` in both zip headers."""
    out = bytearray(data)
    encoded = name.encode()
    for signature, flag_at, method_at, name_len_at, fixed in ((b"PK\x03\x04", 6, 8, 26, 30),
                                                                (b"PK\x01\x02", 8, 10, 28, 46)):
        pos = 0
        while (pos := out.find(signature, pos)) >= 0:
            length = int.from_bytes(out[pos + name_len_at: pos + name_len_at + 2], "little")
            if bytes(out[pos + fixed: pos + fixed + length]) == encoded:
                if flags is not None:
                    out[pos + flag_at: pos + flag_at + 2] = flags.to_bytes(2, "little")
                if method is not None:
                    out[pos + method_at: pos + method_at + 2] = method.to_bytes(2, "little")
            pos += 4
    return bytes(out)


def hostile_priors(good: Path) -> Iterator[tuple[str, bytes]]:
    """(label, bytes) of priors archives that numpy.load mishandles: each member kind of issue 14, class 2."""
    with zipfile.ZipFile(good) as archive:
        members = [(info.filename, archive.read(info)) for info in archive.infolist()]
    names = [n for n, _ in members]
    target = "action0_eigenposes.npy"
    assert target in names
    yield "encrypted member", _patch_zip_members(npz_bytes(members), target, flags=0x1)
    yield "unknown compression method", _patch_zip_members(npz_bytes(members), target, method=99)
    yield "member declaring 10^13 float64s", npz_bytes(
        [(n, npy_header((10**13,)) if n == target else d) for n, d in members])
    yield "metadata without the .npy suffix", npz_bytes(
        [(n.removesuffix(".npy") if n == "metadata.npy" else n, d) for n, d in members])
    # 512 MiB of deflated zeros in 0.5 MB: a real array, refused before it is read
    zeros = npy_header(((512 << 20) // 8,))
    with zipfile.ZipFile(buffer := io.BytesIO(), "w", zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for n, d in members:
            if n != target:
                archive.writestr(n, d)
        with archive.open(target, "w", force_zip64=True) as member:
            member.write(zeros)
            step = bytes(1 << 20)
            for _ in range(512):
                member.write(step)
    yield "zip bomb (512 MiB of zeros in one member)", buffer.getvalue()
    yield "member of Python objects", npz_bytes([(n, _pickled_npy() if n == target else d) for n, d in members])
    yield "zip directory pointing outside the file", _central_offset(npz_bytes(members), target, 1 << 40)


def _pickled_npy() -> bytes:
    member = io.BytesIO()
    np.lib.format.write_array(member, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    return member.getvalue()


def _central_offset(data: bytes, name: str, offset: int) -> bytes:
    """Member ``name``'s local-header offset in the central directory set to ``offset`` (32-bit field)."""
    out = bytearray(data)
    encoded = name.encode()
    pos = 0
    while (pos := out.find(b"PK\x01\x02", pos)) >= 0:
        length = int.from_bytes(out[pos + 28: pos + 30], "little")
        if bytes(out[pos + 46: pos + 46 + length]) == encoded:
            out[pos + 42: pos + 46] = min(offset, 0xFFFFFFFE).to_bytes(4, "little")
        pos += 4
    return bytes(out)


def crafted_cases(folder: Path, samples: list[Sample]) -> Iterator[tuple[str, str, Path]]:
    """(description, kind, path) of hand-made hostile files: values, shapes, topics, schemas, metadata."""
    base = small_recording()
    T = base.n_frames

    def rec(name: str, **changes: Any) -> tuple[str, str, Path]:
        path = folder / f"crafted-{name}.mcap"
        _unvalidated(path, dataclasses.replace(base, **changes))
        return name, "recording", path

    kp = base.keypoints
    poses = base.poses
    assert poses is not None
    for label, value in (("nan", np.nan), ("inf", np.inf), ("huge", 1e300)):
        bad = kp.astype(np.float64) if label == "huge" else kp.copy()
        bad[T // 2, 3, 0] = value
        yield rec(f"keypoint-{label}", keypoints=bad)
        bad_poses = poses.copy()
        bad_poses[T // 3 : T // 3 + 5, 10] = value
        yield rec(f"pose-{label}", poses=bad_poses)
        bad_joints = base.joints.copy()  # type: ignore[union-attr]
        bad_joints[1, 2] = value
        yield rec(f"joints-{label}", joints=bad_joints)
    bad = kp.copy()
    bad[5, :, 2] = 7.0
    yield rec("confidence-7", keypoints=bad)
    yield rec("keypoints-20", keypoints=np.ascontiguousarray(kp[:, :20]))
    yield rec("poses-26", poses=np.ascontiguousarray(poses[:, :26]))
    yield rec("joints-22", joints=np.concatenate([base.joints, base.joints[:, :1]], axis=1))  # type: ignore[index]
    yield rec("timestamps-backwards", timestamps_ns=base.timestamps_ns[::-1].copy())
    yield rec("timestamps-equal", timestamps_ns=np.zeros(T, dtype=np.int64))
    yield rec("phase-inf", phase=np.full(T, np.inf))
    yield rec("executions-out-of-range", info=dataclasses.replace(
        base.info, executions=[dataclasses.replace(e, end=T + 50) for e in base.info.executions]))
    source = next(s.data for s in samples if s.kind == "recording")
    for topic in (S.TOPIC_CALIBRATION, S.TOPIC_SHAPE, S.TOPIC_KEYPOINTS, S.TOPIC_POSE):
        path = folder / f"crafted-no{topic.replace('/', '-')}.mcap"
        rewrite(source, path, drop=topic)
        yield f"missing-topic{topic}", "recording", path
    for topic, schema in ((S.TOPIC_KEYPOINTS, "foxglove.PointCloud"), (S.TOPIC_CALIBRATION, "handreplay.v1.Keypoints2D")):
        path = folder / f"crafted-schema{topic.replace('/', '-')}.mcap"
        rewrite(source, path, schema=(topic, schema))
        yield f"wrong-schema{topic}", "recording", path
    for key, value in (("n_frames", "99999999999999999999"), ("n_frames", "-3"), ("schema_version", "999"),
                       ("schema_version", "x")):
        path = folder / f"crafted-meta-{key}-{len(value)}.mcap"
        rewrite(source, path, metadata=(S.METADATA_RECORDING, key, value))
        yield f"metadata {key}={value}", "recording", path
    for key, value in (("executions", "[{\"action\": 3}]"), ("fps", "nan"), ("actions", "{}"), ("executions", "[[[")):
        path = folder / f"crafted-seq-{key}-{len(value)}.mcap"
        rewrite(source, path, metadata=(S.METADATA_SEQUENCE, key, value))
        yield f"metadata {key}={value}", "recording", path
    run = next((s for s in samples if s.kind == "run"), None)
    if run is not None:
        for value in ("{", "[]", '{"input": "x", "priors": 3}', '{"input": {"path": 5, "sha256": null}}',
                      json.dumps({"input": {"path": "/nonexistent/x.mcap", "sha256": "0" * 64, "dataset": {"version": 7}},
                                  "priors": {"path": "/nonexistent/p.npz", "sha256": "f" * 64}, "frames": [1e308]})):
            path = folder / f"crafted-run-{len(value)}.mcap"
            rewrite(run.data, path, metadata=(S.METADATA_RUN, "lineage", value))
            yield f"run lineage {value[:30]}", "run", path
    good = load_priors(Path(__file__).resolve().parent.parent / "recordings" / "priors.npz")
    del good  # loading it once checks that the bundled file is sane before crafting variants
    with np.load(Path(__file__).resolve().parent.parent / "recordings" / "priors.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    variants: dict[str, dict[str, np.ndarray]] = {
        "nan-mean": {**arrays, "action0_mean": arrays["action0_mean"] * np.nan},
        "inf-eigenposes": {**arrays, "action0_eigenposes": arrays["action0_eigenposes"] * np.inf},
        "wrong-shape": {**arrays, "action0_mean": arrays["action0_mean"][:, :5]},
        "int-array": {**arrays, "action0_mean": arrays["action0_mean"].astype(np.int64)},
        "no-metadata": {k: v for k, v in arrays.items() if k != "metadata"},
        "metadata-garbage": {**arrays, "metadata": np.array("{nope")},
        "metadata-huge": {**arrays, "metadata": np.array(json.dumps({**meta, "n_frames": 10**12}))},
        "metadata-sigma-nan": {**arrays, "metadata": np.array(json.dumps(
            {**meta, "actions": [{**meta["actions"][0], "sigma2": float("nan")}] + meta["actions"][1:]}))},
        "metadata-types": {**arrays, "metadata": np.array(json.dumps({**meta, "actions": "x", "training": 5}))},
        "metadata-bytes": {**arrays, "metadata": np.array(b"{}")},
    }
    for name, value in variants.items():
        path = folder / f"crafted-priors-{name}.npz"
        _npz(path, value)
        yield f"priors {name}", "priors", path
    path = folder / "crafted-priors-pickle.npz"
    _npz(path, {**arrays, "metadata": np.array([{"exec": "code"}], dtype=object)}, allow_pickle=True)
    yield "priors with a pickled object array", "priors", path


REFUSE = {
    "recording": frozenset({"read_recording", "_stream", "info", "view", "train", "run"}),
    "run": frozenset({"_read_run", "info", "export"}),
    "priors": frozenset({"load_priors", "train", "run"}),
}
"""What must refuse a file of hostile values (reader names, command words): the rest reads only its
metadata (the metadata reader; ``lineage``, which checks a run's lineage record but not its messages),
refuses for other reasons, or salvages (``recover`` keeps the frames before the first invalid one, and
says where it stopped)."""
DEEP_JSON = "[" * 100_000 + "]" * 100_000


def duplicate_messages(source: bytes, path: Path, topics: tuple[str, ...]) -> None:
    """A copy of an MCAP file with every message on ``topics`` written twice (a merge gone wrong)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    reader = make_reader(io.BytesIO(source), validate_crcs=True)
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=8192)
        writer.start(profile="", library="fuzz")
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            if channel.id not in channels:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            for _ in range(2 if channel.topic in topics else 1):
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()


def hostile_value_cases(folder: Path, samples: list[Sample]) -> Iterator[tuple[str, str, Path, frozenset[str]]]:
    """(description, kind, path, what must refuse) of valid containers holding hostile values (issue 23)."""
    from handreplay.formats.recording import View
    from handreplay.tracking.camera import Camera
    from handreplay.tracking.hand_model import HandShape
    from handreplay.tracking.rig import RigCamera

    base = small_recording()
    info = base.info
    first = info.executions[0]

    def rec(name: str, **changes: Any) -> tuple[str, str, Path, frozenset[str]]:
        path = folder / f"values-{name}.mcap"
        _unvalidated(path, dataclasses.replace(base, **changes))
        return f"values {name}", "recording", path, REFUSE["recording"]

    for name, camera in (("focal-0", Camera(fx=0.0)), ("focal-nan", Camera(fy=float("nan"))),
                         ("focal-negative", Camera(fx=-615.0)), ("focal-1e30", Camera(fx=1e30, fy=1e30)),
                         ("principal-inf", Camera(cx=float("inf"))), ("height-0", Camera(height=0))):
        yield rec(name, camera=camera)
    for fps in (float("nan"), 0.0, -30.0):
        yield rec(f"fps-{fps}", info=dataclasses.replace(info, fps=fps))
    yield rec("execution-backwards", info=dataclasses.replace(info, executions=[
        dataclasses.replace(first, start=first.end, end=first.start), *info.executions[1:]]))
    yield rec("execution-undeclared", info=dataclasses.replace(info, executions=[
        dataclasses.replace(first, action="moonwalk"), *info.executions[1:]]))
    assert base.labels is not None and base.phase is not None and base.poses is not None
    labels = list(base.labels)
    labels[2] = "moonwalk"
    yield rec("label-undeclared", labels=labels)
    phase = base.phase.copy()
    phase[2] = 5.0
    yield rec("phase-5", phase=phase)
    s = base.shape
    yield rec("bones-1e30", shape=HandShape(s.wrist, s.bases, s.rest_rotvecs, s.bone_lengths * 1e30, s.joint_tilts))
    far = base.keypoints.astype(np.float64)
    far[2, :, 0], far[2, :, 2] = 1e30, 1.0
    yield rec("keypoints-1e30", keypoints=far)
    poses = base.poses.copy()
    poses[2, 12] = np.nan
    yield rec("ground-truth-nan", poses=poses)
    # A second camera (issue 24's rigs): its calibration and its pose in the rig pass the same validator.
    for name, camera, position in (("view-focal-0", Camera(fx=0.0), (0.1, 0.0, 0.0)),
                                   ("view-position-1e300", base.camera, (1e300, 0.0, 0.0))):
        rig_camera = object.__new__(RigCamera)  # as a foreign writer's /tf holds it (RigCamera checks finite only)
        for attribute, value in (("camera", camera), ("position", position), ("orientation", (1.0, 0.0, 0.0, 0.0))):
            object.__setattr__(rig_camera, attribute, value)
        yield rec(name, views=[View(rig_camera, base.keypoints.copy(), base.timestamps_ns.copy())])
    real = mcap_writer.calibration_message

    def distorted(camera: Camera, ts: int) -> Any:
        message = real(camera, ts)
        message.D[:] = [0.1, -0.02, 0.0, 0.0, 0.0]
        return message

    mcap_writer.calibration_message = distorted  # type: ignore[assignment]
    try:
        case = rec("distortion")
    finally:
        mcap_writer.calibration_message = real  # type: ignore[assignment]
    yield case
    source = next(s.data for s in samples if s.kind == "recording")
    for record, key in ((S.METADATA_GENERATOR, "json"), (S.METADATA_SEQUENCE, "executions")):
        path = folder / f"values-deep-{key}.mcap"
        rewrite(source, path, metadata=(record, key, DEEP_JSON))
        yield f"values deep {record}.{key}", "recording", path, REFUSE["recording"]
    with np.load(Path(__file__).resolve().parent.parent / "recordings" / "priors.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    action0 = meta["actions"][0]
    variants: dict[str, dict[str, np.ndarray]] = {
        "sigma2-1e-300": {**arrays, "metadata": np.array(json.dumps(
            {**meta, "actions": [{**action0, "sigma2": 1e-300}, *meta["actions"][1:]]}))},
        "pose-sigma2-1e-300": {**arrays, "metadata": np.array(json.dumps(
            {**meta, "pose_prior": {**meta["pose_prior"], "sigma2": 1e-300}}))},
        "change-cov-1e-30": {**arrays, "pose_change_cov": np.eye(20) * 1e-30},
        "eigenposes-1e32": {**arrays, "action0_eigenposes": arrays["action0_eigenposes"] * 1e32},
        "n_components-string": {**arrays, "metadata": np.array(json.dumps(
            {**meta, "actions": [{**action0, "n_components": "4"}, *meta["actions"][1:]]}))},
        "calibration-strings": {**arrays, "metadata": np.array(json.dumps(
            {**meta, "pose_prior": {**meta["pose_prior"], "calibration": {"pooled": {"a": "x"}}}}))},
        "deep-metadata": {**arrays, "metadata": np.array(DEEP_JSON)},
    }
    for name, value in variants.items():
        path = folder / f"values-priors-{name}.npz"
        _npz(path, value)
        yield f"values priors {name}", "priors", path, REFUSE["priors"]
    run = next((s for s in samples if s.kind == "run"), None)
    if run is None:
        return
    from mcap.reader import make_reader

    lineage = json.loads(next(r for r in make_reader(io.BytesIO(run.data)).iter_metadata()
                              if r.name == S.METADATA_RUN).metadata["lineage"])
    for name, value in (("other-format", json.dumps({**lineage, "format": "someone.else"})),
                        ("future-version", json.dumps({**lineage, "format_version": 99})),
                        ("settings-list", json.dumps({**lineage, "settings": [1]})),
                        ("deep", DEEP_JSON)):
        path = folder / f"values-run-{name}.mcap"
        rewrite(run.data, path, metadata=(S.METADATA_RUN, "lineage", value))
        yield f"values run lineage {name}", "run", path, REFUSE["run"] | {"lineage"}
    for topic in (S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION):
        path = folder / f"values-run-twice{topic.replace('/', '-')}.mcap"
        duplicate_messages(run.data, path, (topic,))
        yield f"values run with every {topic} message twice", "run", path, REFUSE["run"]


def mutate(data: bytes, rng: np.random.Generator, others: list[bytes]) -> tuple[str, bytes]:
    """One random damage to ``data``: (description, damaged bytes)."""
    kind = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    n = len(data)
    at = int(rng.integers(0, n))
    if kind == "truncate":
        return f"truncate at {at}", data[:at]
    if kind == "flip":
        out = bytearray(data)
        flips = [(int(rng.integers(0, n)), int(rng.integers(8))) for _ in range(int(rng.integers(1, 9)))]
        for pos, bit in flips:
            out[pos] ^= 1 << bit
        return f"flip {flips}", bytes(out)
    if kind == "splice":
        other = others[int(rng.integers(len(others)))]
        a = int(rng.integers(0, len(other)))
        b = min(len(other), a + int(rng.integers(1, 65536)))
        return f"splice other[{a}:{b}] at {at}", data[:at] + other[a:b] + data[at:]
    length = int(rng.integers(1, 4096))
    if kind == "overwrite":
        return f"overwrite {length} at {at}", data[:at] + rng.bytes(length) + data[at + length:]
    if kind == "delete":
        return f"delete {length} at {at}", data[:at] + data[at + length:]
    return f"repeat {length} at {at}", data[:at + length] + data[at:]


# --- targets ---------------------------------------------------------------------------------


def _stream(path: Path) -> None:
    with RecordingReader(path) as reader:
        for _ in reader.frames():
            pass


def _read_run(path: Path) -> None:
    from handreplay.formats.run_file import read_lineage, read_run

    read_lineage(path)
    read_run(path)


def _read_metadata(path: Path) -> None:
    from handreplay.common.mcap_file import read_metadata

    read_metadata(path, salvage=True)


READERS: dict[str, tuple[Callable[[Path], object], ...]] = {
    "recording": (read_recording, _stream, recover_recording, _read_metadata),
    "run": (_read_run, _read_metadata, recover_recording),
    "priors": (load_priors,),
}


def commands(kind: str, path: Path, out: Path, heavy: bool) -> list[tuple[Callable[[list[str]], int], list[str]]]:
    """In-process CLI calls for one input; ``out`` is a folder for outputs (holding ``existing.*``)."""
    calls: list[tuple[Callable[[list[str]], int], list[str]]] = [
        (replay_main, ["lineage", str(path)]),
        (replay_main, ["recover", str(path), str(out / "recovered.mcap"), "--force"]),
        (replay_main, ["recover", str(path), str(out / "existing.mcap")]),  # must refuse: exists
        (replay_main, ["train", "--info", str(path)]),
    ]
    if kind != "priors":
        calls += [(recorder_main, ["info", str(path)]), (recorder_main, ["info", "--recover", str(path)]),
                  (replay_main, ["export", str(path), "--format", "csv", "-o", str(out / "export.csv"), "--force"])]
    if heavy and kind == "recording":
        calls += [
            (replay_main, ["run", str(path), "--tracker", "lm-free", "--frames", "0:4", "--no-rrd", "--out",
                           str(out / "run.mcap"), "--force"]),
            (replay_main, ["view", str(path), "--out", str(out / "view.rrd"), "--force"]),
            (replay_main, ["view", str(path), "--out", str(out / "existing.rrd")]),
            (replay_main, ["train", str(path), "--out", str(out / "existing.npz"), "--components", "1"]),
            (replay_main, ["train", str(path), "--out", str(out / "priors.npz"), "--components", "1", "--force"]),
            (recorder_main, ["dataset", "verify", "--root", str(path.parent)]),
            (recorder_main, ["dataset", "status", "--root", str(path.parent)]),
        ]
    if heavy and kind == "priors":
        calls.append((replay_main, ["run", str(out / "base.mcap"), "--priors", str(path), "--frames", "0:4",
                                    "--particles", "8", "--no-rrd", "--out", str(out / "existing.mcap")]))
    return calls


@contextlib.contextmanager
def _quiet() -> Iterator[tuple[io.StringIO, io.StringIO]]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        yield out, err


@contextlib.contextmanager
def _deadline(seconds: float) -> Iterator[None]:
    def alarm(signum: int, frame: Any) -> None:
        raise Hang(f"still running after {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.name.startswith("existing.")}


def _check_outputs(folder: Path, before: dict[str, bytes]) -> str | None:
    temps = [p.name for p in folder.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]
    if temps:
        return f"temporary files left behind: {temps}"
    if _snapshot(folder) != before:
        return "an existing output was changed without --force"
    return None


def run_case(tally: Tally, label: str, kind: str, path: Path, out: Path, *, heavy: bool,
             must_refuse: frozenset[str] = frozenset()) -> None:
    """Feed one file to every reader and command of its kind; failures go to ``tally``.

    ``must_refuse``: reader names and command words for which success means a silent misread
    (a schema whose fields mean something else): only a clean error counts as passing there.
    """
    tally.case()
    before = _snapshot(out)
    peak = _peak_mb()
    for reader in READERS[kind]:
        problem = _call_reader(reader, path)
        if problem == "ok" and reader.__name__ in must_refuse:
            problem = "read without an error: a silent misread"
        if problem in ("ok", "clean"):
            tally.outcome(problem)
        elif problem is not None:
            tally.outcome("failure", f"{label}: {reader.__name__}: {problem}")
    for main, argv in commands(kind, path, out, heavy):
        rc, problem = _call_cli(main, argv)
        name = " ".join(a if "/" not in a else Path(a).name for a in argv)
        if problem is None and rc == 0 and argv[0] in must_refuse and "--recover" not in argv:
            problem = "exit 0: a silent misread"
        if problem is None and argv[0] == "recover" and "--force" in argv and rc in (0, 3):
            tally.recoveries += 1
            problem = _check_recovered(out / "recovered.mcap")
        if problem is not None:
            tally.outcome("failure", f"{label}: {name}: {problem}")
        else:
            tally.outcome("ok" if rc == 0 else "clean")
    problem = _check_outputs(out, before)
    if problem:
        tally.failure(f"{label}: {problem}")
    grown = _peak_mb() - peak
    if grown > MEMORY_MB:
        tally.failure(f"{label}: peak memory grew by {grown:.0f} MB (more than {MEMORY_MB} MB)")


def _peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _call_reader(reader: Callable[[Path], object], path: Path) -> str | None:
    try:
        with _quiet(), _deadline(CASE_SECONDS):
            reader(path)
    except InputError as error:
        return "clean" if "\n" not in str(error) else f"multi-line error: {error!r}"
    except Hang as error:
        return f"hang: {error}"
    except BaseException as error:  # noqa: BLE001 - any other escape is what we hunt for
        return f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=-4)}"
    return "ok"


def _call_cli(main: Callable[[list[str]], int], argv: list[str]) -> tuple[int, str | None]:
    try:
        with _quiet() as (_out, err), _deadline(CASE_SECONDS):
            try:
                rc = main(argv)
            except SystemExit as exit_:
                rc = exit_.code if isinstance(exit_.code, int) else 2
    except Hang as error:
        return -1, f"hang: {error}"
    except BaseException as error:  # noqa: BLE001
        return -1, f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=-4)}"
    text = err.getvalue()
    errors = [line for line in text.splitlines() if ": error:" in line]
    if "Traceback" in text:
        return rc, f"traceback on stderr:\n{text[-2000:]}"
    if rc not in (0, 1, 2, 3):
        return rc, f"exit code {rc}"
    if len(errors) > 1:
        return rc, f"{len(errors)} error lines: {errors[:3]}"
    if rc != 0 and not errors and argv[0] != "recover":
        return rc, f"exit {rc} without an error line: {text[-300:]!r}"
    return rc, None


def _check_recovered(path: Path) -> str | None:
    """A salvaged output must be a complete MCAP file that the library reads with CRCs on."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            reader.get_summary()
            for _ in reader.iter_messages(log_time_order=False):
                pass
    except Exception as error:  # noqa: BLE001
        return f"recovered file is not valid MCAP: {type(error).__name__}: {error}"
    return None


# --- the classes of issue 14 -------------------------------------------------------------------


def _schema_variant(name: str, rng: np.random.Generator) -> tuple[str, bytes] | None:
    """Our schema of message ``name`` with two fields of one message it reaches given each other's numbers."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet
    from mcap_protobuf.schema import build_file_descriptor_set

    from handreplay.schemas.messages import MESSAGE_TYPES

    fds = FileDescriptorSet.FromString(build_file_descriptor_set(MESSAGE_TYPES[name]).SerializeToString())
    messages = [(f".{f.package}.{m.name}", m) for f in fds.file for m in f.message_type if len(m.field) >= 2]
    reachable = {f".{name}"}
    for _ in range(4):  # the messages our root reaches through its fields (a few levels suffice here)
        for full, message in messages:
            if full in reachable:
                reachable |= {field.type_name for field in message.field if field.type_name}
    candidates = [(full, m) for full, m in messages if full in reachable]
    if not candidates:
        return None
    full, message = candidates[int(rng.integers(len(candidates)))]
    i, j = rng.choice(len(message.field), size=2, replace=False)
    fa, fb = message.field[int(i)], message.field[int(j)]
    fa.number, fb.number = fb.number, fa.number
    return f"{full.lstrip('.')}: {fa.name} <-> {fb.name}", fds.SerializeToString()


_RECORDING_DECODERS = frozenset({"read_recording", "_stream", "info", "view", "train", "run"})
"""Readers and commands that decode a recording's messages: with a foreign schema they must refuse."""


def declared_size_cases(folder: Path, source: bytes, rng: np.random.Generator, n: int
                        ) -> Iterator[tuple[str, str, Path]]:
    """Frame counts, chunk sizes, array shapes and npz members that promise far more than the file holds."""
    from handreplay.common.mcap_file import MAX_CHUNK_BYTES

    priors = Path(__file__).resolve().parent.parent / "recordings" / "priors.npz"
    for label, data in hostile_priors(priors):
        path = folder / "declared-priors.npz"
        path.write_bytes(data)
        yield f"priors: {label}", "priors", path
    with zipfile.ZipFile(priors) as archive:
        members = [(info.filename, archive.read(info)) for info in archive.infolist()]
    per_frame = [t for t, spec in S.RECORDING_TOPICS.items() if spec.per_frame and t != S.TOPIC_IMAGE]
    for index in range(n):
        path = folder / "declared.mcap"
        variant = index % 4
        if variant == 0:
            topic = per_frame[int(rng.integers(len(per_frame)))]
            count = min(2**64 - 1, int(10 ** rng.uniform(5, 19.3)))
            try:
                path.write_bytes(declare_messages(source, topic, count))
            except StopIteration:  # that topic is not in the sample
                continue
            yield f"statistics declare {count} messages on {topic}", "recording", path
        elif variant in (1, 2):
            declared = int(rng.integers(MAX_CHUNK_BYTES + 1, 2**62)) if variant == 1 else int(rng.integers(1, 1 << 16))
            content_size = bool(rng.integers(2)) if variant == 1 else False
            bomb_recording(path, small_recording(), expands_to=64 << 20, declared=declared, content_size=content_size)
            yield f"a chunk of 64 MB of zeros declaring {declared} bytes", "recording", path
        else:
            name, _ = members[int(rng.integers(len(members)))]
            shape = tuple(int(10 ** rng.uniform(1, 7)) for _ in range(int(rng.integers(1, 4))))
            path = folder / "declared.npz"
            path.write_bytes(npz_bytes([(m, npy_header(shape) if m == name else d) for m, d in members]))
            yield f"priors member {name} declaring shape {shape}", "priors", path


def schema_cases(folder: Path, source: bytes, rng: np.random.Generator, n: int
                 ) -> Iterator[tuple[str, str, Path, frozenset[str]]]:
    """Schemas with our names and other field numbers (must be refused), or damaged descriptor bytes."""
    topics = [t for t in S.RECORDING_TOPICS if t != S.TOPIC_IMAGE]
    for index in range(n):
        topic = topics[int(rng.integers(len(topics)))]
        name = S.RECORDING_TOPICS[topic].schema
        path = folder / "schema.mcap"
        if index % 5 == 4:  # the descriptor's bytes damaged: refused or (by chance) still our schema
            from mcap_protobuf.schema import build_file_descriptor_set

            from handreplay.schemas.messages import MESSAGE_TYPES

            data = bytearray(build_file_descriptor_set(MESSAGE_TYPES[name]).SerializeToString())
            for _ in range(int(rng.integers(1, 6))):
                data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
            try:
                rewrite(source, path, schema_data=(topic, bytes(data)))
            except StopIteration:
                continue
            yield f"{topic}: damaged descriptor bytes", "recording", path, frozenset()
            continue
        variant = _schema_variant(name, rng)
        if variant is None:
            continue
        label, data = variant
        rewrite(source, path, schema_data=(topic, data))
        with open(path, "rb") as f:
            present = f.read()
        if topic.encode() not in present:  # the sample has no such topic: nothing to misread
            continue
        yield f"{topic}: {label}", "recording", path, _RECORDING_DECODERS


def _bad_path(rng: np.random.Generator) -> str:
    """A manifest path that climbs out of the dataset root, one way or another."""
    k = int(rng.integers(1, 7))
    name = ["x.mcap", "etc/hostname", "passwd", "a.mcap"][int(rng.integers(4))]
    forms = ["../" * k + name, "/" + name, "/etc/passwd", "a/" + "../" * (k + 1) + name, "./" + name, name + "/.",
             "a//" + name, "..", "sub/./" + name, "C:/" + name, ("../" * k)[:-1]]
    return forms[int(rng.integers(len(forms)))]


def run_manifest_cases(tally: Tally, folder: Path, source: bytes, rng: np.random.Generator, n: int) -> None:
    """Forged dataset stores naming paths outside the root: every command must refuse the dataset."""
    import dataclasses
    import hashlib

    from handreplay.recorder.dataset import Dataset, manifest_text

    root = folder / "dataset"
    root.mkdir(parents=True, exist_ok=True)
    (root / "a.mcap").write_bytes(source)
    with _quiet():
        recorder_main(["dataset", "commit", "--root", str(root), "-m", "fuzz"])
    store = root / ".handreplay"
    good_head = (store / "HEAD").read_text()
    entry = next(iter(Dataset(root).manifest(good_head.strip()).values()))
    for index in range(n):
        tally.case()
        paths = [_bad_path(rng) for _ in range(int(rng.integers(1, 3)))]
        entries = [entry] + [dataclasses.replace(entry, path=p) for p in paths if p != entry.path]
        text = manifest_text(entries)
        sha = hashlib.sha256(text.encode()).hexdigest()
        (store / "manifests" / f"{sha}.tsv").write_text(text)
        record = {"format": "handreplay.dataset.version", "format_version": 1, "parent": good_head.strip(),
                  "message": f"forged {index}", "time": "2026-01-01T00:00:00Z", "manifest": sha,
                  "files": len(entries), "bytes": 1}
        data = (json.dumps(record, indent=2, sort_keys=True, ensure_ascii=False) + "\n").encode()
        version = hashlib.sha256(data).hexdigest()
        (store / "versions" / f"{version}.json").write_bytes(data)
        (store / "HEAD").write_text(version + "\n")
        for argv in (["verify", "--jobs", "1"], ["status", "--jobs", "1"], ["log"], ["diff", "HEAD~1", "HEAD"]):
            full = ["dataset", argv[0], "--root", str(root), *argv[1:]]
            with _quiet() as (_out, err):
                rc = recorder_main(full)
            if rc == 2 and "corrupt dataset store" in err.getvalue() and "outside" in err.getvalue():
                tally.outcome("clean")
            else:
                tally.outcome("failure", f"manifest naming {paths}: dataset {argv[0]}: exit {rc}, "
                                         f"{err.getvalue().strip()[-200:]!r} (expected: refused as corrupt)")
        (store / "HEAD").write_text(good_head)


def run_nonregular_cases(tally: Tally, folder: Path, out: Path) -> None:
    """A FIFO, a socket, a device and a folder where a file is expected: refused at once, never read."""
    import socket

    folder.mkdir(parents=True, exist_ok=True)
    fifo = folder / "fifo.mcap"
    if not fifo.exists():
        os.mkfifo(fifo)
    sock_path = folder / "sock.mcap"
    sock = socket.socket(socket.AF_UNIX)
    if sock_path.exists():
        sock_path.unlink()
    sock.bind(str(sock_path))
    directory = folder / "dir.mcap"
    directory.mkdir(exist_ok=True)
    demo = Path(__file__).resolve().parent.parent / "recordings" / "demo.mcap"
    try:
        for target in (fifo, sock_path, Path("/dev/null"), Path("/dev/zero"), directory):
            tally.case()
            before = _snapshot(out)
            calls = [
                (recorder_main, ["info", str(target)]), (recorder_main, ["info", "--recover", str(target)]),
                (replay_main, ["view", str(target), "--out", str(out / "nr.rrd"), "--force"]),
                (replay_main, ["run", str(target), "--no-rrd", "--out", str(out / "nr.mcap"), "--force"]),
                (replay_main, ["recover", str(target), str(out / "nr-rec.mcap"), "--force"]),
                (replay_main, ["train", str(target), "--out", str(out / "nr.npz"), "--force"]),
                (replay_main, ["train", "--info", str(target)]), (replay_main, ["lineage", str(target)]),
                (replay_main, ["run", str(demo), "--priors", str(target), "--no-rrd", "--out", str(out / "nr.mcap"),
                               "--force"]),
            ]
            for main, argv in calls:
                rc, problem = _call_cli(main, argv)
                if problem is None and rc != 2 and not (rc == 1 and argv[0] == "recover"):
                    problem = f"exit {rc}, expected a refusal (2)"
                if problem is None:
                    tally.outcome("clean")
                else:
                    tally.outcome("failure", f"{target.name}: {' '.join(argv[:2])}: {problem}")
            for name in ("nr.rrd", "nr.mcap", "nr-rec.mcap", "nr.npz"):
                if (out / name).exists():
                    tally.failure(f"{target.name}: an output {name} was written from a non-regular input")
            problem = _check_outputs(out, before)
            if problem:
                tally.failure(f"{target.name}: {problem}")
    finally:
        sock.close()


def _mount(*args: str) -> bool:
    import subprocess

    return subprocess.run(["mount", *args], capture_output=True, check=False).returncode == 0


def _umount(target: Path) -> None:
    import subprocess

    subprocess.run(["umount", str(target)], capture_output=True, check=False)


def run_disk_cases(tally: Tally, folder: Path, source: bytes, rng: np.random.Generator, n: int) -> None:
    """Outputs on a read-only bind mount and on a nearly full tmpfs: one line naming the output, nothing left."""
    import subprocess

    if os.geteuid() != 0:
        print("  full and read-only outputs: skipped (mounts need root)", file=sys.stderr)
        return
    folder.mkdir(parents=True, exist_ok=True)
    recording = folder / "in.mcap"
    recording.write_bytes(source)
    with _quiet():
        replay_main(["run", str(recording), "--tracker", "lm-free", "--frames", "0:30", "--no-rrd",
                     "--out", str(folder / "in.run.mcap"), "--force", "--no-timings"])

    def writers(target: Path) -> list[tuple[Callable[[list[str]], int], list[str]]]:
        return [
            (replay_main, ["run", str(recording), "--particles", "50", "--out", str(target / "r.mcap")]),
            (replay_main, ["run", str(recording), "--particles", "50", "--out", str(folder / "r.mcap"), "--force",
                           "--rrd", str(target / "r.rrd")]),
            (replay_main, ["view", str(recording), "--out", str(target / "v.rrd")]),
            (recorder_main, ["synth", "--out", str(target / "s.mcap")]),
            (replay_main, ["recover", str(recording), str(target / "rec.mcap")]),
            (replay_main, ["train", str(recording), "--out", str(target / "p.npz"), "--components", "1"]),
            (replay_main, ["eval", str(folder / "in.run.mcap"), "--out", str(target / "eval")]),
        ]

    source_dir = folder / "ro-source"
    source_dir.mkdir(exist_ok=True)
    targets: list[tuple[str, Path, str]] = [("read-only", folder / "ro", "ro")]
    for index in range(n):
        targets.append((f"full (tmpfs of {int(rng.integers(16, 1024))} KiB)", folder / f"full{index}", "tmpfs"))
    for label, target, kind in targets:
        target.mkdir(exist_ok=True)
        if kind == "ro":
            mounted = _mount("--bind", str(source_dir), str(target)) and _mount("-o", "remount,bind,ro", str(target))
        else:
            size = label.split("of ")[1].split(" ")[0]
            mounted = _mount("-t", "tmpfs", "-o", f"size={size}k", "tmpfs", str(target))
        if not mounted:
            _umount(target)
            print(f"  full and read-only outputs: cannot mount {label}; skipped", file=sys.stderr)
            continue
        try:
            for _main, argv in writers(target):
                tally.case()
                # in its own process, as the console script runs it: after a sink stopped by a full disk,
                # Rerun's runtime may not serve another stream in the same process
                proc = _subprocess(argv)
                try:
                    rc = proc.wait(timeout=180)
                    err = proc.stderr.read()
                    problem = None
                    errors = [line for line in err.splitlines() if ": error:" in line]
                    if "Traceback" in err or len(errors) > 1 or (rc != 0 and len(errors) != 1):
                        problem = f"stderr: {err[-300:]!r}"
                except subprocess.TimeoutExpired:
                    proc.kill()
                    rc, problem = -1, "hang: still running after 180 s"
                if problem is None and rc == 2:
                    tally.outcome("clean")
                elif problem is None and rc == 0:
                    problem = _complete(target)  # it fitted: then every output there must read back
                    tally.outcome("ok") if problem is None else tally.outcome("failure", f"{label}: {argv[0]}: {problem}")
                else:
                    tally.outcome("failure", f"{label}: {' '.join(argv[:1])}: {problem or f'exit {rc}'}")
                temps = [p.name for p in target.rglob(".*.tmp")]
                if temps:
                    tally.failure(f"{label}: {argv[0]}: temporary files left: {temps}")
                for p in target.iterdir():  # room for the next command
                    if p.is_file():
                        p.unlink()
                    elif p.is_dir():
                        import shutil

                        shutil.rmtree(p)
        finally:
            _umount(target)


def _complete(folder: Path) -> str | None:
    """Every output in ``folder`` reads back complete (MCAP by our readers, .rrd by its footer)."""
    from handreplay.replay.rerun_recording import rrd_problem

    for path in folder.rglob("*"):
        if path.suffix == ".rrd" and (problem := rrd_problem(path)):
            return f"{path.name}: {problem}"
        if path.suffix == ".mcap" and (problem := _check_recovered(path)):
            return f"{path.name}: {problem}"
    return None


def _subprocess(argv: list[str]) -> Any:
    import subprocess

    module = "handreplay.recorder.cli" if argv[0] in ("info", "synth", "dataset") else "handreplay.replay.cli"
    return subprocess.Popen([sys.executable, "-m", module, *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def run_concurrent_cases(tally: Tally, folder: Path, source: bytes, rng: np.random.Generator, n: int) -> None:
    """Two commands writing one output at once: one writes it, the other says so; nothing is lost or mixed."""
    folder.mkdir(parents=True, exist_ok=True)
    recording = folder / "in.mcap"
    recording.write_bytes(source)
    for index in range(n):
        tally.case()
        out = folder / f"out{index}"
        out.mkdir()
        which = index % 3
        target = out / ("r.mcap" if which == 0 else "v.rrd" if which == 1 else "p.npz")
        argv = [["run", str(recording), "--tracker", "lm-free", "--frames", "0:60", "--no-rrd", "--out", str(target)],
                ["view", str(recording), "--out", str(target)],
                ["train", str(recording), "--out", str(target), "--components", "1"]][which]
        first = _subprocess(argv)
        time.sleep(float(rng.uniform(0, 1.5)))
        second = _subprocess(argv)
        results = [(proc.wait(timeout=300), proc.stderr.read()) for proc in (first, second)]
        codes = sorted(rc for rc, _ in results)
        errors = [err for rc, err in results if rc != 0]
        if codes != [0, 2] or any("Traceback" in e for e in errors):
            tally.outcome("failure", f"two `{argv[0]}` to one output: exits {codes}: {errors[-1][-300:] if errors else ''}")
        elif not any(w in errors[0] for w in ("output exists already", "appeared at the output path")):
            tally.outcome("failure", f"two `{argv[0]}` to one output: the loser said {errors[0][-200:]!r}")
        else:
            tally.outcome("ok")
            tally.outcome("clean")
        problem = _complete(out)
        if problem:
            tally.failure(f"two `{argv[0]}`: {problem}")
        if which == 2:
            try:
                load_priors(target)
            except InputError as error:
                tally.failure(f"two `train`: the priors written do not load ({error})")
        temps = [p.name for p in out.rglob(".*.tmp")]
        if temps:
            tally.failure(f"two `{argv[0]}`: temporary files left: {temps}")


def run_signal_cases(tally: Tally, folder: Path, source: bytes, rng: np.random.Generator, n: int) -> None:
    """SIGINT or SIGTERM at a random moment (imports included): one line, exit 130/143, nothing left behind."""
    import signal as signals

    folder.mkdir(parents=True, exist_ok=True)
    recording = folder / "in.mcap"
    recording.write_bytes(source)
    for index in range(n):
        tally.case()
        out = folder / f"sig{index}"
        out.mkdir()
        choices = [
            ["run", str(recording), "--particles", "300", "--out", str(out / "r.mcap")],
            ["view", str(recording), "--out", str(out / "v.rrd")],
            ["synth", "--out", str(out / "synth"), "--subjects", "3"],
            ["train", str(recording), "--out", str(out / "p.npz"), "--components", "1"],
            ["recover", str(recording), str(out / "rec.mcap")],
        ]
        argv = choices[int(rng.integers(len(choices)))]
        signum = (signals.SIGINT, signals.SIGTERM)[int(rng.integers(2))]
        delay = float(rng.uniform(0.2, 4.0))
        proc = _subprocess(argv)
        time.sleep(delay)
        proc.send_signal(signum)
        rc = proc.wait(timeout=120)
        err = proc.stderr.read()
        what = f"{signals.Signals(signum).name} after {delay:.1f} s of `{argv[0]}`"
        # rc == -signal with nothing on stderr: the command had finished and the signal came during the
        # interpreter's own exit (Python restores the default handlers there); the shell shows 128 + signal.
        if rc == 0 or (rc == -signum and not err.strip()):
            problem = _complete(out)  # it had finished: its outputs must be whole
            tally.outcome("ok") if problem is None else tally.outcome("failure", f"{what}: {problem}")
        elif rc == 128 + signum and "Traceback" not in err and len(err.strip().splitlines()) <= 2 \
                and "interrupted" in err:
            tally.outcome("clean")
            outputs = [p.name for p in out.rglob("*") if p.is_file() and not p.name.startswith(".")]
            if outputs and argv[0] != "synth":  # synth writes file after file; each written one is complete
                tally.failure(f"{what}: outputs left by an interrupted command: {outputs}")
            elif (problem := _complete(out)) is not None:
                tally.failure(f"{what}: {problem}")
        else:
            tally.outcome("failure", f"{what}: exit {rc}, stderr {err[-400:]!r}")
        temps = [p.name for p in out.rglob(".*.tmp")]
        if temps:
            tally.failure(f"{what}: temporary files left: {temps}")


def fuzz(folder: Path, *, cases: int, seed: int, heavy_every: int = 5, crafted: bool = True,
         classes: tuple[str, ...] = CLASSES, class_cases: int = 8, progress: bool = False) -> Tally:
    """``cases`` random damages (seeded), every hand-made hostile file (``crafted``), and ``class_cases``
    cases of each other class of ``classes`` (``CLASSES``); counts per class in ``Tally.per_class``."""
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / "out"
    out.mkdir(exist_ok=True)
    inputs = folder / "in"
    inputs.mkdir(exist_ok=True)
    samples = make_samples(folder)
    write_recording(out / "base.mcap", small_recording(), chunk_size=8192, overwrite=True)
    for name, data in (("existing.mcap", b"old output"), ("existing.rrd", b"old rrd"), ("existing.npz", b"old npz")):
        (out / name).write_bytes(data)
    tally = Tally()
    rng = np.random.default_rng(seed)
    source = next(s.data for s in samples if s.kind == "recording")
    start = time.perf_counter()

    def report(name: str) -> None:
        if progress:
            c = tally.of(name)
            print(f"  {name}: {c.cases} cases, {c.failures} failures, {time.perf_counter() - start:.0f} s",
                  file=sys.stderr)

    if crafted and "crafted values" in classes:
        tally.current = "crafted values"
        for label, kind, path in crafted_cases(inputs, samples):
            run_case(tally, f"crafted {label}", kind, path, out, heavy=True)
        report(tally.current)
    if "random damage" in classes:
        tally.current = "random damage"
        others = [s.data for s in samples]
        for index in range(cases):
            sample = samples[index % len(samples)]
            what, data = mutate(sample.data, rng, others)
            suffix = ".npz" if sample.kind == "priors" else ".mcap"
            path = inputs / f"case{suffix}"
            path.write_bytes(data)
            run_case(tally, f"seed {seed} case {index} ({sample.name}: {what})", sample.kind, path, out,
                     heavy=index % heavy_every == 0)
            if progress and (index + 1) % 100 == 0:
                report(tally.current)
    if "hostile values" in classes:
        tally.current = "hostile values"
        for label, kind, path, refuse in hostile_value_cases(inputs, samples):
            run_case(tally, label, kind, path, out, heavy=True, must_refuse=refuse)
        report(tally.current)
    if "declared sizes" in classes:
        tally.current = "declared sizes"
        for label, kind, path in declared_size_cases(inputs, source, rng, class_cases):
            run_case(tally, label, kind, path, out, heavy=True)
        report(tally.current)
    if "schema content" in classes:
        tally.current = "schema content"
        for label, kind, path, refuse in schema_cases(inputs, source, rng, class_cases):
            run_case(tally, label, kind, path, out, heavy=True, must_refuse=refuse)
        report(tally.current)
    runners = {
        "forged manifests": lambda: run_manifest_cases(tally, folder / "manifests", source, rng, class_cases),
        "non-regular files": lambda: run_nonregular_cases(tally, folder / "nonregular", out),
        "full and read-only outputs": lambda: run_disk_cases(tally, folder / "disks", source, rng, class_cases),
        "concurrent outputs": lambda: run_concurrent_cases(tally, folder / "concurrent", source, rng, class_cases),
        "signals": lambda: run_signal_cases(tally, folder / "signals", source, rng, class_cases),
    }
    for name, runner in runners.items():
        if name in classes:
            tally.current = name
            runner()
            report(name)
    return tally


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=1000, help="random damages to try (default 1000)")
    parser.add_argument("--class-cases", type=int, default=8,
                        help="cases of each other class (declared sizes, schemas, manifests, disks, concurrency, "
                             "signals; default 8)")
    parser.add_argument("--classes", default="all",
                        help=f"comma-separated classes to run (default all: {', '.join(CLASSES)})")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--heavy-every", type=int, default=5,
                        help="also run view, train, run and dataset commands on every Nth case (default 5)")
    parser.add_argument("--dir", type=Path, help="work folder (default: a temporary one)")
    args = parser.parse_args()
    import tempfile

    classes = CLASSES if args.classes == "all" else tuple(c.strip() for c in args.classes.split(","))
    unknown = set(classes) - set(CLASSES)
    if unknown:
        parser.error(f"unknown classes {sorted(unknown)}; known: {', '.join(CLASSES)}")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        tally = fuzz(args.dir or Path(tmp), cases=args.cases, seed=args.seed, heavy_every=args.heavy_every,
                     classes=classes, class_cases=args.class_cases, progress=True)
    seconds = time.perf_counter() - start
    print(f"seed {args.seed}, {args.cases} random damages, {args.class_cases} cases a class; {seconds:.0f} s")
    print(f"{'class':<28} {'cases':>6} {'calls':>7} {'ok':>6} {'clean errors':>13} {'failures':>9}")
    for name in CLASSES:
        if name in tally.per_class:
            c = tally.per_class[name]
            print(f"{name:<28} {c.cases:>6} {c.calls:>7} {c.ok:>6} {c.clean_errors:>13} {c.failures:>9}")
    print(f"{'all':<28} {tally.cases:>6} {tally.calls:>7} {tally.ok:>6} {tally.clean_errors:>13} "
          f"{len(tally.failures):>9}")
    print(f"replay recover salvaged something (exit 0 or 3) in {tally.recoveries} cases")
    for failure in tally.failures:
        print(f"FAILURE {failure}")
    return 1 if tally.failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
