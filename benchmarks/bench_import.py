"""Import speed and fit residuals of ``recorder import joints`` on a DexYCB-layout archive.

    PYTHONPATH=. python benchmarks/bench_import.py --data ../shared/data/dexycb-grasps --limit 20

Takes up to ``--limit`` sequences spread evenly over the subjects (the first ones of each),
imports them into a temporary folder and prints: sequences/s and frames/s (whole import:
fitting, key postures, simulation, MCAP writing), the time spent fitting, the fit residual
mean and 95th percentile per subject, and, when the npz has ``object_translation``, how
far the grasp-closure key posture lies from the object's motion onset (10 mm).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from handreplay.formats.recording_io import read_recording  # noqa: E402
from handreplay.recorder.importers import joints, shared  # noqa: E402


def spread(archive: joints.JointsArchive, limit: int | None) -> list[int]:
    by_subject: dict[str, list[int]] = defaultdict(list)
    for seq in sorted(archive.rows):
        by_subject[archive.rows[seq]["subject"]].append(seq)
    if limit is None:
        return sorted(archive.rows)
    chosen: list[int] = []
    round_ = 0
    while len(chosen) < limit and any(round_ < len(v) for v in by_subject.values()):
        for subject in sorted(by_subject):
            if round_ < len(by_subject[subject]) and len(chosen) < limit:
                chosen.append(by_subject[subject][round_])
        round_ += 1
    return sorted(chosen)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data" / "dexycb-grasps")
    parser.add_argument("--limit", type=int, default=20, help="sequences (default 20; 0 = all)")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--noise-px", type=float, default=0.0)
    args = parser.parse_args()
    if not args.data.exists():
        print(f"skipped: no data at {args.data}")
        return 0
    archive = joints.load_archive(args.data)
    seqs = spread(archive, args.limit or None)

    fit_seconds = [0.0]
    original = shared.fit_sequence

    def timed_fit(j: np.ndarray) -> shared.FitResult:
        started = time.perf_counter()
        try:
            return original(j)
        finally:
            fit_seconds[0] += time.perf_counter() - started

    if args.jobs == 1:
        shared.fit_sequence = timed_fit  # type: ignore[assignment]
    options = joints.JointsImportOptions(noise_px=args.noise_px)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        summary = joints.import_archive(archive, seqs, tmp, options, jobs=args.jobs, progress=False)
        elapsed = time.perf_counter() - started
        recordings = {p.name: read_recording(p) for p in summary.outputs}
    shared.fit_sequence = original  # type: ignore[assignment]
    n_seq, n_frames = sum(summary.sequences.values()), sum(summary.frames.values())
    print(f"archive {archive.npz_path}: {n_seq} sequences, {n_frames} frames, jobs {args.jobs}")
    print(f"import: {elapsed:.1f} s = {n_seq / elapsed:.2f} sequences/s, {n_frames / elapsed:.0f} frames/s")
    if args.jobs == 1:
        print(f"  of which fitting: {fit_seconds[0]:.1f} s ({fit_seconds[0] / n_frames * 1000:.2f} ms/frame)")
    print(summary.format())
    _keypostures(args.data, archive, seqs, summary, recordings)
    return 0


def _keypostures(data: Path, archive: joints.JointsArchive, seqs: list[int], summary: shared.Summary,
                 recordings: dict) -> None:
    with np.load(archive.npz_path) as npz:
        if "object_translation" not in npz.files:
            return
        objects = npz["object_translation"]
    offsets, rules = [], defaultdict(int)
    for seq, path in zip(seqs, summary.outputs):
        rec = recordings[path.name]
        (ex,) = rec.info.executions
        rules[rec.info.extra["keyposture_rule"]] += 1
        lo, n = int(archive.first[seq]), int(archive.frames[seq])
        kept = np.nonzero(archive.valid[lo : lo + n])[0]
        moved = np.nonzero(np.linalg.norm(objects[lo : lo + n] - objects[lo], axis=1) > 0.01)[0]
        onset = moved[0] if moved.size else n
        offsets.append(int(kept[ex.end]) - int(onset))
    o = np.array(offsets)
    print(f"grasp closure - object motion onset (frames): median {np.median(o):.0f}, "
          f"|offset| <= 3 in {np.mean(np.abs(o) <= 3) * 100:.1f} %; rules {dict(rules)}")


if __name__ == "__main__":
    raise SystemExit(main())
