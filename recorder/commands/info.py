"""``recorder info FILE.mcap``: topics, counts, duration, metadata, labels, camera, ground truth; for a
run file (``replay run``'s output, schemas/RUNS.md): tracker, settings, lineage, frames and summary; for
any other MCAP file: its topics, schemas, counts and time range (``summarise_foreign``)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import handreplay.schemas as S
from handreplay.common.errors import InputError
from handreplay.common.inputs import check_regular

if TYPE_CHECKING:
    from handreplay.formats.recording import Recording

# The readers load numpy and mcap: each function imports what it reads with, so that --help and argument
# errors answer at once.

_MAX_VALUE = 100


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "info",
        help="summarise a recording or a run file: topics, frames, metadata, labels; tracker, lineage, summary",
        description="Summarise a handreplay MCAP recording (topics: schemas/TOPICS.md) or run file (written by "
        "`replay run`, schemas/RUNS.md: tracker, settings, seed, occlusion, input and priors with their sha256, "
        "code version, frames, time in each model, errors). Any other MCAP file: its topics, schemas, message "
        "counts and time range, with a note that it is not a handreplay recording.",
    )
    p.add_argument("file", metavar="FILE.mcap", help="recording or run file to inspect")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument(
        "--recover",
        action="store_true",
        help="for a damaged (e.g. truncated) file: summarise the complete frames before the damage",
    )
    p.add_argument("--full", action="store_true", help="print metadata values in full")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    check_regular(args.file, ".mcap file")  # a missing input: one line at once, before the readers load
    from handreplay.formats.run_file import is_run_file

    if is_run_file(args.file):
        summary = summarise_run(args.file)
        print(json.dumps(summary, indent=2, sort_keys=False) if args.json else format_run_summary(summary, full=args.full))
        return 0
    foreign = summarise_foreign(args.file)
    if foreign is not None:
        print(json.dumps(foreign, indent=2, sort_keys=False) if args.json else format_foreign_summary(foreign))
        return 0
    try:
        summary = summarise(args.file)
    except InputError as error:
        if not args.recover:
            raise
        summary = summarise_recovered(args.file, error)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=False))
    else:
        print(format_summary(summary, full=args.full))
    return 0


def summarise_run(path: str) -> dict[str, Any]:
    """The facts ``recorder info`` prints about a run file, as a JSON-able dict (CRCs checked)."""
    from handreplay.common.mcap_file import McapFile, topics_of
    from handreplay.formats.run_file import read_run, run_records

    with McapFile(path, what="run file") as mcap:
        lineage, summary, _ = run_records(mcap, Path(path))
        counts = mcap.summary.statistics.channel_message_counts if mcap.summary.statistics else {}
        topics = [{"topic": topic, "schema": schema.name if schema is not None else "",
                   "messages": int(counts.get(channel.id, 0))}
                  for topic, (channel, schema) in topics_of(mcap.summary, path).items()]
        library, size = mcap.header.library, mcap.size
    read_run(path)  # every check of the readers of runs (duplicated frames, arrays): what they refuse fails here too
    estimates = next((t for t in topics if t["topic"] == S.TOPIC_RUN_ESTIMATE), None)
    return {
        "file": str(path),
        "kind": "run",
        "size_bytes": size,
        "library": library,
        "format_version": lineage.get("format_version"),
        "run_id": lineage.get("run_id"),
        "tracker": lineage.get("tracker"),
        "settings": lineage.get("settings"),
        "seed": lineage.get("seed"),
        "occlusion": lineage["occlusion"]["spec"],
        "frames": lineage.get("frames"),
        "frames_written": estimates["messages"] if estimates else 0,
        "input": lineage.get("input"),
        "priors": lineage.get("priors"),
        "code_version": lineage.get("code_version"),
        "timings": lineage.get("timings"),
        "topics": topics,
        # None: the run stopped before its last frame (a killed run salvaged by `replay recover`).
        "summary": summary,
    }


def summarise_foreign(path: str) -> dict[str, Any] | None:
    """What ``mcap info`` says of an MCAP file that is not ours (``_is_ours``): header, topics with their
    schemas, encodings and message counts, time range, metadata names; None for a file of ours, or one
    whose summary cannot be read, which the readers of recordings then check (and ``--recover`` salvages).
    A foreign file with a CRC mismatch is an ``InputError`` as one of ours would be."""
    from handreplay.common.mcap_file import McapFile

    try:
        with McapFile(path, validate_crcs=False) as quick:  # the summary only: no pass over a big recording
            if _is_ours(quick.summary):
                return None
    except InputError:
        return None
    with McapFile(path) as mcap:
        summary = mcap.summary
        schemas = {i: schema.name for i, schema in summary.schemas.items()}
        # Every message read (each chunk's CRC checked, as for ours) and counted: the statistics may be absent.
        counts: Counter[int] = Counter()
        start = end = None
        for message in mcap.messages(summary.channels):
            counts[message.channel_id] += 1
            start = message.log_time if start is None else min(start, message.log_time)
            end = message.log_time if end is None else max(end, message.log_time)
        topics = [{"topic": channel.topic, "schema": schemas.get(channel.schema_id, ""),
                   "encoding": channel.message_encoding, "messages": counts[cid]}
                  for cid, channel in sorted(summary.channels.items())]
        return {
            "file": str(path), "kind": "mcap", "handreplay": False, "size_bytes": mcap.size,
            "profile": mcap.header.profile, "library": mcap.header.library, "messages": sum(counts.values()),
            "start_ns": start, "end_ns": end,
            "duration_s": None if start is None or end is None else (end - start) / 1e9,
            "chunks": len(summary.chunk_indexes), "topics": topics,
            "metadata": sorted({index.name for index in summary.metadata_indexes}),
            "attachments": len(summary.attachment_indexes),
        }


def _is_ours(summary: Any) -> bool:
    """A recording or run of ours has ``handreplay.`` metadata records and ``handreplay.v1`` schemas (one
    that lacks a required topic is ours and refused as such); a Foxglove calibration alone is not ours."""
    return any(schema.name.startswith("handreplay.") for schema in summary.schemas.values()) or any(
        index.name.startswith("handreplay.") for index in summary.metadata_indexes)


def format_foreign_summary(s: dict[str, Any]) -> str:
    """The human-readable form of ``summarise_foreign``'s dict."""
    lines = [f"{s['file']}: MCAP file, {s['size_bytes'] / 1e6:.2f} MB: not a handreplay recording or run "
             "(schemas/TOPICS.md, schemas/RUNS.md); its contents:",
             f"profile:      {s['profile'] or '(none)'}    library: {s['library'] or '(none)'}"]
    add = lines.append
    if s["start_ns"] is None:
        add(f"messages:     {s['messages']}")
    else:
        add(f"messages:     {s['messages']} over {s['duration_s']:.3f} s (log times {s['start_ns']} to {s['end_ns']} ns)")
    add(f"chunks:       {s['chunks']}    attachments: {s['attachments']}")
    add(f"metadata:     {', '.join(_short(n, False) for n in s['metadata']) if s['metadata'] else '(none)'}")
    if not s["topics"]:
        add("topics:       none")
        return "\n".join(lines)
    add("topics:")
    width = max(len(t["topic"]) for t in s["topics"])
    schema_width = max(len(t["schema"] or "(no schema)") for t in s["topics"])
    for t in s["topics"]:
        add(f"  {t['topic']:<{width}}  {t['schema'] or '(no schema)':<{schema_width}}  {t['encoding']:<9}  "
            f"{t['messages']:>7} messages")
    return "\n".join(lines)


def _fmt(value: Any, digits: int = 1, unit: str = "") -> str:
    return "-" if value is None else f"{value:.{digits}f}{unit}"


def format_run_summary(s: dict[str, Any], *, full: bool = False) -> str:
    """The human-readable form of ``summarise_run``'s dict."""
    lines: list[str] = []
    add = lines.append
    add(f"{s['file']}: handreplay run (format {s['format_version']}), {s['size_bytes'] / 1e6:.2f} MB, run id {s['run_id']}")
    add(f"tracker:      {s['tracker']}    seed: {s['seed']}    occlusion: {s['occlusion']}")
    # A space after each comma inside nested values too: the lines then break between items, never inside a name.
    settings = ", ".join(f"{k}={json.dumps(v, separators=(', ', ':'))}" for k, v in sorted((s["settings"] or {}).items()))
    add(textwrap.fill(settings if full else _short(settings, True), width=110, initial_indent="settings:     ",
                      subsequent_indent=" " * 14, break_on_hyphens=False, break_long_words=False))
    start, stop = (s["frames"] or [None, None])[:2]
    add(f"frames:       {start}:{stop} of the recording, {s['frames_written']} written")
    source = s["input"] or {}
    dataset = source.get("dataset") if isinstance(source.get("dataset"), dict) else {}
    add(f"input:        {source.get('path')} (sha256 {str(source.get('sha256'))[:12]}, subject {source.get('subject')}, "
        f"{source.get('source')}" + (f", dataset version {str(dataset.get('version'))[:12]} of {dataset.get('root')}"
                                     if dataset else "") + ")")
    priors = s["priors"]
    add(f"priors:       {priors['path']} (sha256 {priors['sha256'][:12]})" if priors else "priors:       none")
    code = s["code_version"] or {}
    dirty = " (dirty)" if code.get("git_dirty") else ""
    commit = f", commit {str(code['git_commit'])[:12]}{dirty}" if code.get("git_commit") else ""
    add(f"code:         handreplay {code.get('handreplay')}{commit}; timings {'recorded' if s['timings'] else 'off'}")
    summary = s["summary"]
    if summary is None:
        add("summary:      none (the run stopped before its last frame)")
    else:
        add(f"summary:      {summary['frames']} frames tracked from frame {summary['first_frame']}, "
            f"{summary['switches']} switches, {_fmt(summary.get('tracking_fps'), 0)} frames/s tracking")
        shares = ", ".join(f"{m} {100 * f:.0f}%" for m, f in summary["model_fraction"].items() if f > 0)
        add(f"time in each: {shares}")
        add(f"mean error:   {_fmt(summary.get('mean_error_mm'), unit=' mm')} 3D, "
            f"{_fmt(summary.get('mean_wrist_aligned_error_mm'), unit=' mm')} wrist-aligned, "
            f"{_fmt(summary.get('mean_pixel_error'), unit=' px')} 2D")
        if summary.get("realtime"):  # replay run --realtime
            add(f"realtime:     {summary['realtime']['dropped_frames']} frames dropped, "
                f"{summary['realtime']['frames_tracked']} tracked at the recording's pace")
    add("topics:")
    width = max(len(t["topic"]) for t in s["topics"])
    schema_width = max(len(t["schema"]) for t in s["topics"])
    for t in s["topics"]:
        add(f"  {t['topic']:<{width}}  {t['schema']:<{schema_width}}  {t['messages']:>7} messages")
    return "\n".join(lines)


def summarise(path: str) -> dict[str, Any]:
    """The facts ``recorder info`` prints, as a JSON-able dict (reads the keypoint and label topics)."""
    from handreplay.formats.recording_io import RecordingReader

    with RecordingReader(path) as reader:
        # Every frame decoded with every check of the readers (formats.recording_reader's validator): a file
        # that they refuse must not pass here.
        labels: Counter[str] = Counter()
        has_label = has_phase = has_pose = has_residual = False
        for frame in reader.frames():
            if frame.label is not None:
                has_label = True
                labels[frame.label] += 1
            has_phase |= frame.phase is not None
            if frame.index == 0:
                has_pose, has_residual = frame.pose is not None, frame.fit_residual is not None
        info = reader.info
        return {
            "file": str(reader.path),
            "size_bytes": reader.path.stat().st_size,
            "library": reader.library,
            "schema_version": reader.schema_version,
            "frames": reader.n_frames,
            "duration_s": (reader.end_ns - reader.start_ns) / 1e9,
            "start_ns": reader.start_ns,
            "end_ns": reader.end_ns,
            "camera": reader.camera.to_dict(),
            "cameras": _cameras(reader.rig),
            "sequence": {"subject": info.subject, "source": info.source, "fps": info.fps, "actions": info.actions},
            "ground_truth": {
                "poses": has_pose,
                "joints": reader.has_joints,
                "labels": has_label,
                "phase": has_phase,
                "fit_residual": has_residual,
            },
            "images": {"count": reader.topics[S.TOPIC_IMAGE].message_count, "format": reader.image_format}
            if reader.has_images
            else None,
            "topics": [
                {"topic": t.topic, "schema": t.schema, "messages": t.message_count} for t in reader.topics.values()
            ],
            "metadata": reader.metadata,
            "labels": dict(sorted(labels.items())),
            "executions": dict(sorted(Counter(ex.action for ex in info.executions).items())),
            "recovered": None,
        }


def _cameras(rig: Any) -> list[dict[str, Any]]:
    """Each camera of a ``tracking.rig.Rig``: frame id, intrinsics, pose in the rig frame, optical axis."""
    return [{"frame_id": S.camera_frame_id(c), "intrinsics": cam.camera.to_dict(), "position": list(cam.position),
             "orientation_wxyz": list(cam.orientation), "optical_axis": [float(v) for v in cam.rotation[2]]}
            for c, cam in enumerate(rig.cameras)]


def summarise_recovered(path: str, error: InputError) -> dict[str, Any]:
    """Like ``summarise`` for the complete frames of a damaged file; ``error`` is why it failed."""
    from handreplay.formats.recording_io import recover_recording

    recovered = recover_recording(path)
    rec: Recording = recovered.recording
    labels = Counter(rec.labels) if rec.labels is not None else Counter()
    info = rec.info
    return {
        "file": str(path),
        "size_bytes": None,
        "library": None,
        "schema_version": None,
        "frames": rec.n_frames,
        "duration_s": (int(rec.timestamps_ns[-1]) - int(rec.timestamps_ns[0])) / 1e9,
        "start_ns": int(rec.timestamps_ns[0]),
        "end_ns": int(rec.timestamps_ns[-1]),
        "camera": rec.camera.to_dict(),
        "cameras": _cameras(rec.rig),
        "sequence": {"subject": info.subject, "source": info.source, "fps": info.fps, "actions": info.actions},
        "ground_truth": {
            "poses": rec.poses is not None,
            "joints": rec.joints is not None,
            "labels": rec.labels is not None,
            "phase": rec.phase is not None,
            "fit_residual": rec.fit_residual is not None,
        },
        "images": {"count": len(rec.images), "format": rec.image_format} if rec.images is not None else None,
        "topics": None,
        "metadata": None,
        "labels": dict(sorted(labels.items())),
        "executions": dict(sorted(Counter(ex.action for ex in info.executions).items())),
        "recovered": {
            "error": error.message,
            "frames": rec.n_frames,
            "expected_frames": recovered.expected_frames,
            "stopped": recovered.stopped,
            "dropped_executions": recovered.dropped_executions,
            "cut_executions": recovered.cut_executions,
            "missing_executions": recovered.missing_executions,
        },
    }


def _short(value: str, full: bool) -> str:
    return value if full or len(value) <= _MAX_VALUE else value[: _MAX_VALUE - 3] + "..."


def format_summary(summary: dict[str, Any], *, full: bool = False) -> str:
    """The human-readable form of ``summarise``'s dict."""
    lines: list[str] = []
    add = lines.append
    recovered = summary["recovered"]
    if recovered is not None:
        add(f"{summary['file']}: DAMAGED: {recovered['error']}")
        add(
            f"recovered: {recovered['frames']} of {recovered['expected_frames']} frames"
            f" (stopped: {recovered['stopped'] or 'end of data'};"
            f" executions left out: {recovered['cut_executions']} cut by the damage,"
            f" {recovered['missing_executions']} wholly in the lost frames)"
        )
    else:
        size = summary["size_bytes"] / 1e6
        add(f"{summary['file']}: handreplay recording, schema version {summary['schema_version']}, {size:.2f} MB")
        add(f"library:      {summary['library']}")
    seq = summary["sequence"]
    fps = seq["fps"]
    measured = (summary["frames"] - 1) / summary["duration_s"] if summary["duration_s"] > 0 else math.nan
    add(
        f"frames:       {summary['frames']} over {summary['duration_s']:.3f} s"
        f" ({measured:.2f} fps measured, {fps:g} fps in metadata)"
    )
    cam = summary["camera"]
    add(
        f"camera:       fx {cam['fx']:g}, fy {cam['fy']:g}, cx {cam['cx']:g}, cy {cam['cy']:g},"
        f" {cam['width']} x {cam['height']} px"
    )
    cameras = summary.get("cameras") or []
    if len(cameras) > 1:  # the rig: every camera's intrinsics and pose in the rig frame (camera 0's)
        add(f"cameras:      {len(cameras)}, poses in the rig frame (camera 0's)")
        for c in cameras:
            k = c["intrinsics"]
            add(f"  {c['frame_id']:<9} fx {k['fx']:g}, fy {k['fy']:g}, cx {k['cx']:g}, cy {k['cy']:g}, "
                f"{k['width']} x {k['height']} px; at ({', '.join(f'{v:.3f}' for v in c['position'])}) m, "
                f"looking along ({', '.join(f'{v:.2f}' for v in c['optical_axis'])})")
    add(f"subject:      {seq['subject']}    source: {seq['source']}")
    add(f"actions:      {', '.join(seq['actions']) if seq['actions'] else '(none)'}")
    truth = [name.replace("_", " ") for name, present in summary["ground_truth"].items() if present]
    add(f"ground truth: {', '.join(truth) if truth else 'none'}")
    images = summary["images"]
    add(f"images:       {images['count']} ({images['format']})" if images else "images:       none")
    if summary["topics"] is not None:
        add("topics:")
        width = max(len(t["topic"]) for t in summary["topics"])
        schema_width = max(len(t["schema"]) for t in summary["topics"])
        for t in summary["topics"]:
            add(f"  {t['topic']:<{width}}  {t['schema']:<{schema_width}}  {t['messages']:>7} messages")
    if summary["metadata"] is not None:
        add("metadata:")
        for name, data in summary["metadata"].items():
            add(f"  {name}" if data else f"  {name}: (empty)")
            for key, value in data.items():
                add(f"    {key}: {_short(value, full)}")
    if summary["labels"] or summary["executions"]:
        add("labels:")
        names = sorted(set(summary["labels"]) | set(summary["executions"]))
        width = max(len(n) for n in names)
        for name in names:
            frames = summary["labels"].get(name, 0)
            executions = summary["executions"].get(name)
            extra = "" if executions is None else f", {executions} execution{'s' if executions != 1 else ''}"
            add(f"  {name:<{width}}  {frames:>6} frames{extra}")
    else:
        add("labels:       none")
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    sys.exit("use `recorder info`")
