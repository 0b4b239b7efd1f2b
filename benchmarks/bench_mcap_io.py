"""Write/read speed of recordings and the memory of streaming versus reading all at once.

Run from the repository root: ``python benchmarks/bench_mcap_io.py [--frames 10000]``.
Prints frames per second and MB for writing (with and without Foxglove annotations),
``read_recording``, streaming with ``RecordingReader.frames()``, and the tracemalloc peak
of streaming through the file versus ``read_recording``.

``read_recording`` is set beside the floor of reading a recording in Python: iterating the
file's messages (CRCs checked) and parsing each with its protobuf class, by the mcap library
(``make_reader(...).iter_messages()``) and by our MCAP layer (``McapFile.messages``), measured
in the same run, for this synthetic recording and for recordings/demo.mcap; target: within
1.25x of the layer's floor (issue 12).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mcap.reader import make_reader  # noqa: E402

import handreplay.schemas as S  # noqa: E402
from handreplay.common.mcap_file import McapFile  # noqa: E402
from handreplay.formats.recording import Execution, Recording, SequenceInfo  # noqa: E402
from handreplay.formats.recording_io import RecordingReader, read_recording, recording_equal, write_recording  # noqa: E402
from handreplay.schemas.messages import MESSAGE_TYPES  # noqa: E402
from handreplay.tracking.camera import Camera  # noqa: E402
from handreplay.tracking.hand_model import default_shape  # noqa: E402


def make(T: int, seed: int = 0) -> Recording:
    """A recording with keypoints, poses, joints, labels, phase and fit residual (no images)."""
    rng = np.random.default_rng(seed)
    keypoints = rng.uniform(0, 600, (T, 21, 3)).astype(np.float32)
    keypoints[..., 2] = (rng.uniform(size=(T, 21)) > 0.2) * rng.uniform(0.5, 1, (T, 21))
    labels = ["free" if (i // 300) % 2 == 0 else "pinch" for i in range(T)]
    phase = np.array([np.nan if lab == "free" else (i % 300) / 299 for i, lab in enumerate(labels)])
    executions = [Execution("pinch", s, s + 150, s + 299) for s in range(300, T - 299, 600)]
    return Recording(
        keypoints=keypoints,
        timestamps_ns=np.arange(T, dtype=np.int64) * 33_333_333,
        camera=Camera(),
        shape=default_shape(),
        poses=rng.normal(size=(T, 27)),
        joints=rng.normal(size=(T, 21, 3)),
        labels=labels,
        phase=phase,
        fit_residual=rng.uniform(0, 0.01, T),
        info=SequenceInfo(subject="bench", source="synthetic", actions=["pinch"], executions=executions),
    )


def _time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _peak(fn) -> int:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


TARGET_READ_RATIO = 1.25
DEMO = Path(__file__).resolve().parent.parent / "recordings" / "demo.mcap"


# The topics read_recording reads (the Foxglove annotations only serve viewers).
READ_TOPICS = (S.TOPIC_KEYPOINTS, S.TOPIC_IMAGE, S.TOPIC_POSE, S.TOPIC_JOINTS, S.TOPIC_LABEL, S.TOPIC_CALIBRATION,
               S.TOPIC_SHAPE)


def _types(summary) -> dict[int, object]:
    return {cid: MESSAGE_TYPES[summary.schemas[ch.schema_id].name] for cid, ch in summary.channels.items()
            if ch.topic in READ_TOPICS}


def _iterate_and_parse_mcap(path: Path) -> None:
    """The messages read_recording reads, through the mcap library (CRCs checked), each parsed by its protobuf class."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        types = _types(reader.get_summary())
        for _schema, channel, message in reader.iter_messages(topics=list(READ_TOPICS)):
            types[channel.id].FromString(message.data)


def _iterate_and_parse_layer(path: Path) -> None:
    """The same through common.mcap_file, the layer read_recording reads with."""
    with McapFile(path) as mcap:
        types = _types(mcap.summary)
        for message in mcap.messages(types):
            types[message.channel_id].FromString(message.data)


def read_floor(path: Path, T: int, repeats: int) -> None:
    import os

    # Interleaved, best of ``repeats`` each: on a shared machine the minimum is the steadiest figure.
    best = {"read": np.inf, "mcap": np.inf, "layer": np.inf}
    for _ in range(repeats):
        for key, fn in (("read", read_recording), ("mcap", _iterate_and_parse_mcap), ("layer", _iterate_and_parse_layer)):
            t0 = time.perf_counter()
            fn(path)
            best[key] = min(best[key], time.perf_counter() - t0)
    t_read, t_mcap, t_layer = best["read"], best["mcap"], best["layer"]
    print(f"{path.name} ({T} frames): read_recording {t_read * 1e3:.0f} ms; iterate + parse: mcap library "
          f"{t_mcap * 1e3:.0f} ms, our MCAP layer {t_layer * 1e3:.0f} ms; read_recording = {t_read / t_mcap:.2f}x the "
          f"library's, {t_read / t_layer:.2f}x the layer's (target <= {TARGET_READ_RATIO}x); load average "
          f"{os.getloadavg()[0]:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    T, repeats = args.frames, args.repeats
    rec = make(T)
    arrays_mb = sum(a.nbytes for a in (rec.keypoints, rec.poses, rec.joints, rec.phase, rec.fit_residual)) / 1e6
    print(f"{T} frames: keypoints, poses, joints, labels, phase, fit residual ({arrays_mb:.1f} MB of arrays)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        plain = Path(tmp) / "plain.mcap"
        t_write = _time(lambda: write_recording(path, rec, overwrite=True), repeats)
        t_plain = _time(lambda: write_recording(plain, rec, overwrite=True, annotations=False), repeats)
        size, plain_size = path.stat().st_size / 1e6, plain.stat().st_size / 1e6
        print(f"write, with annotations:    {t_write:6.2f} s  {T / t_write:8.0f} frames/s  {size:6.1f} MB")
        print(f"write, without annotations: {t_plain:6.2f} s  {T / t_plain:8.0f} frames/s  {plain_size:6.1f} MB")
        t_read = _time(lambda: read_recording(path), repeats)
        print(f"read_recording:             {t_read:6.2f} s  {T / t_read:8.0f} frames/s")

        def stream() -> int:
            with RecordingReader(path) as reader:
                return sum(1 for _ in reader.frames())

        t_stream = _time(stream, repeats)
        print(f"RecordingReader.frames():   {t_stream:6.2f} s  {T / t_stream:8.0f} frames/s")
        t_open = _time(lambda: RecordingReader(path).close(), repeats)
        print(f"open (summary, metadata, CRC of the whole file): {t_open * 1e3:.1f} ms")
        assert recording_equal(rec, read_recording(path))
        peak_stream = _peak(stream)
        peak_all = _peak(lambda: read_recording(path))
        print(f"peak memory (tracemalloc): streaming {peak_stream / 1e6:.2f} MB, read_recording {peak_all / 1e6:.2f} MB"
              f" ({peak_all / peak_stream:.0f}x)")
        read_floor(path, T, max(repeats, 7))
    if DEMO.exists():
        read_floor(DEMO, read_recording(DEMO).n_frames, 21)


if __name__ == "__main__":
    main()
