"""``recorder info FILE.mcap``: topics, counts, duration, metadata, labels, camera, ground truth."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from typing import Any

import handreplay.schemas as S
from handreplay.recorder.errors import InputError
from handreplay.recorder.mcap_io import RecordingReader, recover_recording
from handreplay.recorder.recording import Recording

_MAX_VALUE = 100


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "info",
        help="summarise a recording: topics, frames, metadata, labels",
        description="Summarise a handreplay MCAP recording (topics: schemas/TOPICS.md).",
    )
    p.add_argument("file", metavar="FILE.mcap", help="recording to inspect")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument(
        "--recover",
        action="store_true",
        help="for a damaged (e.g. truncated) file: summarise the complete frames before the damage",
    )
    p.add_argument("--full", action="store_true", help="print metadata values in full")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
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


def summarise(path: str) -> dict[str, Any]:
    """The facts ``recorder info`` prints, as a JSON-able dict (reads the keypoint and label topics)."""
    with RecordingReader(path) as reader:
        for _ in reader.keypoints():  # a file that the readers refuse must not pass here
            pass
        labels: Counter[str] = Counter()
        has_label = has_phase = has_pose = has_residual = False
        if reader.has_labels:
            for _, message in reader.messages(S.TOPIC_LABEL):
                has_label |= message.HasField("label")
                has_phase |= message.HasField("phase")
                if message.HasField("label"):
                    labels[message.label] += 1
        if reader.has_poses:
            _, first = next(reader.messages(S.TOPIC_POSE))
            has_pose, has_residual = first.HasField("pose"), first.HasField("fit_residual")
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


def summarise_recovered(path: str, error: InputError) -> dict[str, Any]:
    """Like ``summarise`` for the complete frames of a damaged file; ``error`` is why it failed."""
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
