"""One clock (schemas/TOPICS.md, schemas/RUNS.md): a recording and its run lie on one timeline.

Opened together in Foxglove, the run's estimate must appear over the recording's frames: every MCAP
log time of the run, and every header stamp of its Foxglove messages, is the log time of a frame of
the recording it was made from.
"""

from __future__ import annotations

from pathlib import Path

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


def _times(path: Path) -> tuple[set[int], set[int]]:
    """(log times, header stamps in ns) of every message of an MCAP file, decoded as Foxglove does."""
    logs: set[int] = set()
    stamps: set[int] = set()

    def visit(message: object) -> None:
        for field, value in message.ListFields():  # type: ignore[attr-defined]
            if field.message_type is None:
                continue
            values = value if field.label == field.LABEL_REPEATED else [value]
            for item in values:
                if field.message_type.full_name == "google.protobuf.Timestamp":
                    stamps.add(item.seconds * 10**9 + item.nanos)
                else:
                    visit(item)

    with open(path, "rb") as f:
        for _, _, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            logs.add(message.log_time)
            visit(decoded)
    return logs, stamps


def test_a_run_lies_on_its_recordings_timeline(tmp_path: Path) -> None:
    out = tmp_path / "pf.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm", "--frames", "30:45", "--no-rrd", "--no-timings",
                        "--occlude", "finger=index@35-40", "--out", str(out)]) == 0
    recording_logs, recording_stamps = _times(DEMO)
    run_logs, run_stamps = _times(out)
    assert recording_stamps <= recording_logs  # the recording's own stamps are its frame times
    frames = sorted(recording_logs)[30:45]
    assert run_logs == set(frames)
    assert run_stamps and run_stamps <= set(frames)
