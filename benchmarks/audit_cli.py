"""Hostile content against every command, counted: tracebacks, hangs, and exit 0 where a refusal was due.

Run from the repository root: ``python benchmarks/audit_cli.py [--dir DIR] [--only CLASS]``.

``benchmarks/fuzz.py`` damages containers and crafts recordings, runs and priors; this audit covers
what reaches the commands by other doors (issue 23's re-audit), each case one in-process CLI call
judged by ``fuzz._call_cli`` (a traceback, a hang past ``fuzz.CASE_SECONDS``, an exit code other
than 0-3, or more than one error line is a failure):

- ``json``: the importers' JSON (``recorder import openpose`` frame files and ``--calibration``,
  ``recorder video --calibration``): nested 100 000 deep, over 64 MiB, NaN, wrong types;
- ``shape``: shape-model files (``replay train-shape --info``, ``replay run --shape estimate
  --shape-model``): NaN or infinite arrays, wrong shapes, metadata of the wrong types or too deep;
- ``run``: run files whose messages hold NaN, another shape or the wrong dtype (``view``, ``eval``,
  ``diff``, ``recorder info``, ``lineage``);
- ``args``: command-line values: NaN, infinities, huge, zero and negative numbers, repeated or
  empty specs, for every numeric option of ``run``, ``train``, ``train-shape``, ``sweep`` and the
  recorder's ``synth`` and ``import openpose``.

A case marked ``refuse`` fails when its command exits 0 (a silent wrong result); the others may
succeed or refuse, as long as they do it cleanly. Prints each failure and a table of counts.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import fuzz  # noqa: E402  (beside this script)

from handreplay.recorder.cli import main as recorder_main  # noqa: E402
from handreplay.replay.cli import main as replay_main  # noqa: E402

Main = Callable[[list[str]], int]
Case = tuple[str, Main, list[str], bool]
"""(label, main, argv, must refuse)."""
CLASSES = ("json", "shape", "run", "args")


def _frame(keypoints: object) -> str:
    return json.dumps({"version": 1.3, "people": [{"hand_right_keypoints_2d": keypoints}]})


def json_cases(folder: Path) -> Iterator[Case]:
    good = _frame([float(v) for v in np.tile([300.0, 200.0, 0.9], 21)])
    calibration = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    frames = {
        "deep": fuzz.DEEP_JSON,
        "nan": good.replace("300.0", "NaN", 1),
        "people-object": json.dumps({"people": {"a": 1}}),
        "keypoints-strings": _frame(["1"] * 63),
        "keypoints-nested": _frame([[1, 2, 3]] * 21),
        "bool-values": _frame([True] * 63),
        "not-utf8": "\udcff",
        "huge": None,
    }
    for name, content in frames.items():
        folder_ = folder / f"openpose-{name}"
        folder_.mkdir()
        (folder_ / "a.json").write_text(good)
        bad = folder_ / "b.json"
        if content is None:
            with open(bad, "wb") as f:
                f.truncate((64 << 20) + 1)
        elif content == "\udcff":
            bad.write_bytes(b'{"people": ["\xff"]}')
        else:
            bad.write_text(content)
        yield (f"openpose frame {name}", recorder_main,
               ["import", "openpose", str(folder_), "--out", str(folder / f"op-{name}.mcap")], True)
    calibrations = {
        "deep": fuzz.DEEP_JSON,
        "list": "[1, 2]",
        "nan": json.dumps(calibration).replace("500.0", "NaN", 1),
        "string-fx": json.dumps({**calibration, "fx": "500"}),
        "bool-width": json.dumps({**calibration, "width": True}),
        "float-width": json.dumps({**calibration, "width": 640.5}),
        "zero-height": json.dumps({**calibration, "height": 0}),
        "huge-width": json.dumps({**calibration, "width": 10**12}),
        "negative-cx": json.dumps({**calibration, "cx": -1e30}),
    }
    frames_folder = folder / "openpose-good"
    frames_folder.mkdir()
    (frames_folder / "a.json").write_text(good)
    for name, content in calibrations.items():
        path = folder / f"calibration-{name}.json"
        path.write_text(content)
        yield (f"calibration {name}", recorder_main,
               ["import", "openpose", str(frames_folder), "--calibration", str(path), "--out",
                str(folder / f"cal-{name}.mcap")], name != "negative-cx")
        if name != "negative-cx":  # the calibration is read before the video: refused before any detection
            yield (f"video calibration {name}", recorder_main,
                   ["video", str(ROOT / "recordings" / "samples" / "clip.mp4"), "--calibration", str(path),
                    "--out", str(folder / f"video-{name}.mcap")], True)


def shape_cases(folder: Path, sample: Path) -> Iterator[Case]:
    with np.load(ROOT / "recordings" / "shape_model.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    variants = {
        "nan-mean": {**arrays, "mean": arrays["mean"] * np.nan},
        "inf-components": {**arrays, "components": np.full_like(arrays["components"], np.inf)},
        "negative-variances": {**arrays, "variances": -arrays["variances"]},
        "zero-variances": {**arrays, "variances": arrays["variances"] * 0},
        "short-mean": {**arrays, "mean": arrays["mean"][:5]},
        "int-log-size": {**arrays, "log_size": np.array([1, 2])},
        "no-lever": {k: v for k, v in arrays.items() if k != "lever"},
        "huge-lever": {**arrays, "lever": np.array(1e300)},
        "deep-metadata": {**arrays, "metadata": np.array(fuzz.DEEP_JSON)},
        "metadata-list": {**arrays, "metadata": np.array("[]")},
        "settings-string": {**arrays, "metadata": np.array(json.dumps({**meta, "settings": "x"}))},
        "training-ints": {**arrays, "metadata": np.array(json.dumps({**meta, "training": [1, 2]}))},
        "format-other": {**arrays, "metadata": np.array(json.dumps({**meta, "format": "other"}))},
        "singular-precision": {**arrays, "finger_precision": arrays["finger_precision"] * 0},
    }
    for name, value in variants.items():
        path = folder / f"shape-{name}.npz"
        fuzz._npz(path, value)
        yield f"shape model {name}: --info", replay_main, ["train-shape", "--info", str(path)], True
        yield (f"shape model {name}: run", replay_main,
               ["run", str(sample), "--tracker", "lm-free", "--shape", "estimate", "--shape-model", str(path),
                "--frames", "0:6", "--no-rrd", "--out", str(folder / f"shape-run-{name}.mcap")], True)


def run_cases(folder: Path, run: Path) -> Iterator[Case]:
    import handreplay.schemas as S
    from handreplay.schemas.v1 import handreplay_pb2 as pb

    def edited(edit: Callable[[pb.TrackerEstimate], None]) -> Callable[[bytes], bytes]:
        def apply(data: bytes) -> bytes:
            message = pb.TrackerEstimate.FromString(data)
            edit(message)
            return message.SerializeToString()
        return apply

    def nan_pose(m: pb.TrackerEstimate) -> None:
        m.pose.data = np.full(27, np.nan).tobytes()

    def short_pose(m: pb.TrackerEstimate) -> None:
        m.pose.data, m.pose.shape[:] = np.zeros(5).tobytes(), [5]

    def int_joints(m: pb.TrackerEstimate) -> None:
        m.joints.dtype, m.joints.data = "<i8", np.zeros(63, np.int64).tobytes()

    def huge_joints(m: pb.TrackerEstimate) -> None:
        m.joints.data = np.full(63, 1e300).tobytes()

    def unknown_model(m: pb.TrackerEstimate) -> None:
        m.model = "moonwalk"

    def frame_beyond(m: pb.TrackerEstimate) -> None:
        m.frame = 10**9

    def nan_phase(m: pb.TrackerEstimate) -> None:
        m.phase = float("inf")

    for name, edit in (("nan-pose", nan_pose), ("short-pose", short_pose), ("int-joints", int_joints),
                       ("huge-joints", huge_joints), ("unknown-model", unknown_model),
                       ("frame-beyond", frame_beyond), ("inf-phase", nan_phase)):
        path = folder / f"run-{name}.mcap"
        fuzz.rewrite(run.read_bytes(), path, message_edit=(S.TOPIC_RUN_ESTIMATE, 3, edited(edit)))
        for main, argv in ((replay_main, ["view", str(path), "--out", str(folder / f"run-{name}.rrd")]),
                           (replay_main, ["eval", str(path)]), (replay_main, ["diff", str(path), str(run)]),
                           (recorder_main, ["info", str(path)])):
            yield f"run {name}: {argv[0]}", main, argv, argv[0] != "info"
        yield f"run {name}: lineage", replay_main, ["lineage", str(path)], False


ARGS: dict[str, list[str]] = {
    "--particles": ["0", "-5", "nan", "1e30", "1000000000", "2.5"],
    "--seed": ["-1", "nan", str(2**70), "1.5"],
    "--frames": ["5:2", "-3:", "nan:4", "0:1e30", ":", "0:0", "a:b"],
    "--hand-length": ["0", "-10", "nan", "inf", "1e30"],
    "--occlude": ["drop=nan", "drop=2", "drop=-0.1", "drop=0.4,drop=0.5", "fingers=0.4:-3", "", "drop"],
    "--corrupt": ["jitter=nan", "jitter=-1", "", "nonsense=1"],
    "--smooth": ["lag=0", "lag=-1", "lag=nan", "lag=1e9", "interval=3"],
    "--scene-particles": ["-1", "nan", "1e12"],
}
"""``replay run`` options and values each should refuse, but for those in ``MEANINGFUL``."""
MEANINGFUL = {("--frames", ":"), ("--occlude", ""), ("--corrupt", ""), ("--smooth", "interval=3")}
"""Values that say something (every frame; no occlusion; the keypoints as recorded; interval smoothing)."""


def args_cases(folder: Path, sample: Path) -> Iterator[Case]:
    for option, values in ARGS.items():
        for value in values:
            yield (f"run {option} {value!r}", replay_main,
                   ["run", str(sample), "--tracker", "lm-free", "--frames", "0:6", "--no-rrd",
                    "--out", str(folder / "args-run.mcap"), "--force", option, value]
                   if option != "--frames" else
                   ["run", str(sample), "--tracker", "lm-free", "--no-rrd", "--out", str(folder / "args-run.mcap"),
                    "--force", option, value], (option, value) not in MEANINGFUL)
    for option, value in (("--components", "0"), ("--components", "nan"), ("--components", "1e9"),
                          ("--variance", "nan"), ("--variance", "1.5"), ("--variance", "0"), ("--frames", "1"),
                          ("--frames", "1e9"), ("--seed", "nan"), ("--max-iter", "0"), ("--max-iter", "-1"),
                          ("--em", "nope")):
        yield (f"train {option} {value!r}", replay_main,
               ["train", str(sample), "--out", str(folder / "args-priors.npz"), "--force", option, value], True)
    for value in ("0", "-1", "nan", "1e9"):
        yield (f"train-shape --components {value!r}", replay_main,
               ["train-shape", str(sample), "--out", str(folder / "args-shape.npz"), "--force", "--components",
                value], True)
    for option, value in (("--jobs", "0"), ("--jobs", "-2"), ("--jobs", "nan"), ("--seeds", "a,b"),
                          ("--seeds", ""), ("--trackers", "nope"), ("--trackers", ""), ("--particles", "nan")):
        yield (f"sweep {option} {value!r}", replay_main,
               ["sweep", str(sample), "--out", str(folder / "args-sweep"), option, value], True)
    for option, value in (("--executions-per-action", "-1"), ("--executions-per-action", "1e9"),
                          ("--executions-per-action", "0"), ("--subjects", "0"), ("--subjects", "-1"),
                          ("--free-frames", "-5"), ("--free-frames", "nan"), ("--seed", "nan"),
                          ("--first-subject", "-1"), ("--actions", "moonwalk"), ("--preset", "nope")):
        yield (f"synth {option} {value!r}", recorder_main,
               ["synth", "--out", str(folder / "args-synth.mcap"), "--force", option, value], True)
    for option, value in (("--fps", "nan"), ("--fps", "0"), ("--fx", "0"), ("--fx", "nan"), ("--width", "0"),
                          ("--width", "1e12"), ("--cx", "inf"), ("--hand", "both")):
        yield (f"import openpose {option} {value!r}", recorder_main,
               ["import", "openpose", str(ROOT / "recordings" / "samples" / "openpose_json"), "--out",
                str(folder / "args-op.mcap"), "--force", option, value], True)


def audit(folder: Path, only: tuple[str, ...] = CLASSES) -> tuple[Counter[str], list[str]]:
    """Counts per class and outcome (ok, refused, failure), and the failures' descriptions."""
    samples = fuzz.make_samples(folder)
    sample = folder / "sample.mcap"
    run = folder / "sample-run.mcap"
    assert any(s.kind == "run" for s in samples), "the sample run could not be made"
    cases: dict[str, Callable[[], Iterator[Case]]] = {
        "json": lambda: json_cases(folder),
        "shape": lambda: shape_cases(folder, sample),
        "run": lambda: run_cases(folder, run),
        "args": lambda: args_cases(folder, sample),
    }
    counts: Counter[str] = Counter()
    failures: list[str] = []
    for name in only:
        for label, main, argv, must_refuse in cases[name]():
            rc, problem = fuzz._call_cli(main, argv)
            if problem is None and rc == 0 and must_refuse:
                problem = "exit 0: a refusal was due (a silent wrong result)"
            outcome = "failure" if problem is not None else "ok" if rc == 0 else "refused"
            counts[name, outcome] += 1  # type: ignore[index]
            if problem is not None:
                failures.append(f"[{name}] {label}: {problem.strip()[:600]}")
    return counts, failures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, help="work folder (default: a temporary one)")
    parser.add_argument("--only", action="append", choices=CLASSES, help="a class to run (repeatable; default all)")
    args = parser.parse_args()
    only = tuple(args.only or CLASSES)
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dir or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        counts, failures = audit(folder, only)
    for failure in failures:
        print(failure)
    print(f"{'class':<8} {'calls':>6} {'ok':>6} {'refused':>8} {'failures':>9}")
    for name in only:
        row = [counts[name, k] for k in ("ok", "refused", "failure")]  # type: ignore[index]
        print(f"{name:<8} {sum(row):>6} {row[0]:>6} {row[1]:>8} {row[2]:>9}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
