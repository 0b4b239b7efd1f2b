"""Valid containers with hostile content (issue 23, classes 1, 3, 4 and 5), driven through the CLIs:
every file that parses but holds what no writer of ours writes is one line naming the file and exit 2,
never a traceback, never a success with non-finite output.

1. numbers that poison (the recording validator of ``formats.recording_reader``, the model validators
   of ``formats.model_check``, the tracker's output check of ``replay.runner``);
3. run files as inputs (the versioned run schema of ``formats.run_file``);
4. deep or huge JSON metadata (``common.json_limits``);
5. model files' content (priors, shape models, training on bad ground truth).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from support import load_fuzz, one_line_error

import handreplay.schemas as S
from handreplay.common import json_limits
from handreplay.common.errors import InputError
from handreplay.formats import recording_writer
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay import pipeline
from handreplay.replay.cli import main as replay_main
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import HandShape

fuzz = load_fuzz()  # benchmarks/fuzz.py: its crafting helpers

ROOT = Path(__file__).resolve().parents[1]
PRIORS = ROOT / "recordings" / "priors.npz"
SHAPE_MODEL = ROOT / "recordings" / "shape_model.npz"
DEEP = "[" * 100_000 + "]" * 100_000


def refused(capsys: pytest.CaptureFixture[str], main: Callable[[list[str]], int], argv: list[str],
            path: Path, *words: str) -> str:
    """``main(argv)`` exits 2 with one line naming ``path`` (and holding ``words``)."""
    capsys.readouterr()
    code = main(argv)
    err = one_line_error(capsys)
    assert code == 2, (argv, err)
    assert str(path) in err, err
    for word in words:
        assert word in err, err
    return err


@pytest.fixture(scope="module")
def base() -> Any:
    return fuzz.small_recording()


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory, base: Any) -> Path:
    path = tmp_path_factory.mktemp("content") / "sample.mcap"
    write_recording(path, base, chunk_size=8192)
    return path


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory, sample: Path) -> Path:
    out = tmp_path_factory.mktemp("content-run") / "run.mcap"
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--frames", "0:12", "--out", str(out),
                        "--no-rrd", "--no-timings"]) == 0
    return out


def _hostile(path: Path, recording: Any) -> Path:
    fuzz._unvalidated(path, recording)
    return path


def _reads(path: Path, out: Path) -> list[tuple[Callable[[list[str]], int], list[str]]]:
    return [
        (recorder_main, ["info", str(path)]),
        (replay_main, ["run", str(path), "--tracker", "lm-free", "--no-rrd", "--out", str(out / "r.mcap")]),
        (replay_main, ["view", str(path), "--out", str(out / "v.rrd")]),
    ]


# --- 1. numbers that poison ------------------------------------------------------------------


def _shape(base: Any, factor: float) -> HandShape:
    s = base.shape
    return HandShape(s.wrist, s.bases, s.rest_rotvecs, s.bone_lengths * factor, s.joint_tilts)


CAMERAS = {
    "focal-0": (dict(fx=0.0), "focal length fx"),
    "focal-nan": (dict(fy=float("nan")), "focal length fy"),
    "focal-negative": (dict(fx=-600.0), "focal length fx"),
    "focal-1e30": (dict(fx=1e30, fy=1e30), "focal length fx"),
    "principal-inf": (dict(cx=float("inf")), "principal point cx"),
    "width-0": (dict(width=0), "no image size"),
}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_camera_values_are_refused_by_every_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any,
                                                   name: str) -> None:
    changes, words = CAMERAS[name]
    path = _hostile(tmp_path / f"{name}.mcap", dataclasses.replace(base, camera=dataclasses.replace(Camera(),
                                                                                                    **changes)))
    for main, argv in _reads(path, tmp_path):
        refused(capsys, main, argv, path, words)
    assert not (tmp_path / "r.mcap").exists() and not (tmp_path / "v.rrd").exists()


def test_a_second_camera_far_beyond_any_rig_is_refused_by_every_reader_and_the_writer(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any) -> None:
    """Camera 1 at 1e300 m (finite, so RigCamera took it) was read, run and viewed with exit 0."""
    from handreplay.formats.recording import View
    from handreplay.tracking.rig import RigCamera

    far = object.__new__(RigCamera)  # as a foreign writer's /tf holds it
    for attribute, value in (("camera", base.camera), ("position", (1e300, 0.0, 0.0)),
                             ("orientation", (1.0, 0.0, 0.0, 0.0))):
        object.__setattr__(far, attribute, value)
    recording = dataclasses.replace(base, views=[View(far, base.keypoints.copy(), base.timestamps_ns.copy())])
    path = _hostile(tmp_path / "far.mcap", recording)
    for main, argv in _reads(path, tmp_path):
        refused(capsys, main, argv, path, "within 1000 m of camera 0")
    with pytest.raises(InputError, match="view 1: .*within 1000 m"):
        write_recording(tmp_path / "written.mcap", recording)
    near = dataclasses.replace(recording, views=[View(RigCamera(base.camera, (0.1, 0.0, 0.0)), base.keypoints.copy(),
                                                      base.timestamps_ns.copy())])
    write_recording(tmp_path / "near.mcap", near)  # a rig of metres is what the bound keeps


def test_distortion_is_refused_not_ignored(tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    real = recording_writer.calibration_message

    def distorted(camera: Camera, ts: int) -> Any:
        message = real(camera, ts)
        message.D[:] = [0.1, -0.02, 0.0, 0.0, 0.0]
        return message

    monkeypatch.setattr(recording_writer, "calibration_message", distorted)
    path = _hostile(tmp_path / "distorted.mcap", base)
    monkeypatch.undo()
    for main, argv in _reads(path, tmp_path):
        refused(capsys, main, argv, path, "distortion")


def _sequence_cases(base: Any) -> dict[str, tuple[dict[str, Any], str]]:
    info, T = base.info, base.n_frames
    first = info.executions[0]
    labels = list(base.labels)
    labels[3] = "jazz_hands"
    phase = base.phase.copy()
    phase[4] = 5.0
    return {
        "fps-nan": (dict(info=dataclasses.replace(info, fps=float("nan"))), "frame rate"),
        "fps-0": (dict(info=dataclasses.replace(info, fps=0.0)), "frame rate"),
        "fps-negative": (dict(info=dataclasses.replace(info, fps=-30.0)), "frame rate"),
        "execution-backwards": (dict(info=dataclasses.replace(info, executions=[
            dataclasses.replace(first, start=first.end, end=first.start), *info.executions[1:]])), "execution 0"),
        "execution-undeclared": (dict(info=dataclasses.replace(info, executions=[
            dataclasses.replace(first, action="moonwalk"), *info.executions[1:]])), "does not declare"),
        "execution-beyond": (dict(info=dataclasses.replace(info, executions=[
            dataclasses.replace(first, end=T + 5), *info.executions[1:]])), "execution 0"),
        "label-undeclared": (dict(labels=labels), "jazz_hands"),
        "phase-5": (dict(phase=phase), "phase 5.0"),
        "bones-1e30": (dict(shape=_shape(base, 1e30)), "bone"),
        "bones-tiny": (dict(shape=_shape(base, 1e-9)), "bone"),
    }


@pytest.mark.parametrize("name", ["fps-nan", "fps-0", "fps-negative", "execution-backwards", "execution-undeclared",
                                  "execution-beyond", "label-undeclared", "phase-5", "bones-1e30", "bones-tiny"])
def test_sequence_values_are_refused_by_every_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any,
                                                     name: str) -> None:
    changes, word = _sequence_cases(base)[name]
    path = _hostile(tmp_path / f"{name}.mcap", dataclasses.replace(base, **changes))
    for main, argv in _reads(path, tmp_path):
        refused(capsys, main, argv, path, word)
    assert not list(tmp_path.glob("r.mcap*")) and not (tmp_path / "v.rrd").exists()


def test_writer_refuses_what_readers_refuse(tmp_path: Path, base: Any) -> None:
    with pytest.raises(InputError, match="focal length"):
        write_recording(tmp_path / "x.mcap", dataclasses.replace(base, camera=Camera(fx=0.0)))
    with pytest.raises(InputError, match="frame rate"):
        write_recording(tmp_path / "x.mcap", dataclasses.replace(base, info=dataclasses.replace(base.info, fps=0.0)))
    assert not (tmp_path / "x.mcap").exists()


@pytest.mark.parametrize("value", [1e30, -1e7])
def test_far_visible_keypoints_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any,
                                           value: float) -> None:
    kp = base.keypoints.astype(np.float64)
    kp[2:, :, 0] = value
    kp[2:, :, 2] = 1.0
    path = _hostile(tmp_path / "far.mcap", dataclasses.replace(base, keypoints=kp))
    for main, argv in _reads(path, tmp_path):
        refused(capsys, main, argv, path, "frame 2", "beyond")


def test_nan_ground_truth_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], base: Any) -> None:
    poses = base.poses.copy()
    poses[5, 12] = np.nan
    path = _hostile(tmp_path / "nan-angles.mcap", dataclasses.replace(base, poses=poses))
    refused(capsys, replay_main, ["train", str(path), "--out", str(tmp_path / "p.npz"), "--components", "1"], path,
            "frame 5", "NaN")
    refused(capsys, recorder_main, ["info", str(path)], path, "frame 5")
    assert not (tmp_path / "p.npz").exists()


class _Poisoned:
    """A tracker whose estimates turn NaN from frame ``at`` on (what a singular model or a bad camera made)."""

    def __init__(self, inner: Any, at: int) -> None:
        self._inner, self._at, self._n = inner, at, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _poison(self, estimate: Any) -> Any:
        self._n += 1
        if self._n <= self._at:
            return estimate
        return dataclasses.replace(estimate, pose=np.full(27, np.nan), joints=np.full((21, 3), np.nan))

    def start(self, observation: Any) -> Any:
        return self._poison(self._inner.start(observation))

    def step(self, observation: Any) -> Any:
        return self._poison(self._inner.step(observation))


def _poison_tracker(monkeypatch: pytest.MonkeyPatch, at: int) -> None:
    real = pipeline.make_tracker
    monkeypatch.setattr(pipeline, "make_tracker", lambda *a, **k: _Poisoned(real(*a, **k), at))


def test_a_non_finite_estimate_is_an_error_and_no_run_is_written(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                 sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _poison_tracker(monkeypatch, 3)
    out = tmp_path / "nan-run.mcap"
    err = refused(capsys, replay_main, ["run", str(sample), "--tracker", "lm-free", "--out", str(out), "--no-rrd"],
                  sample, "frame 3", "not finite", "pose")
    assert "wrote" not in err
    assert list(tmp_path.iterdir()) == []


def test_eval_and_diff_refuse_a_run_with_non_finite_estimates(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A run written by a version without the output checks (or edited): made here with the checks off.
    from handreplay.formats import run_file
    from handreplay.replay import runner

    _poison_tracker(monkeypatch, 2)
    monkeypatch.setattr(runner, "check_estimate", lambda estimate, index: None)
    monkeypatch.setattr(run_file, "_beyond", lambda frame, arrays: None)
    out = tmp_path / "nan-run.mcap"
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--frames", "0:10", "--out", str(out),
                        "--no-rrd", "--no-timings"]) == 0
    monkeypatch.undo()
    refused(capsys, replay_main, ["eval", str(out)], out, "non-finite")
    refused(capsys, replay_main, ["diff", str(out), str(out)], out, "non-finite")


# --- 5. model files' content -----------------------------------------------------------------


def _npz_arrays(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    return arrays, json.loads(str(arrays["metadata"]))


def _with_meta(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any], Callable[..., dict[str, np.ndarray]]]:
    """(arrays, metadata, edit) of a model file: ``edit(**changes)`` gives its arrays with the metadata changed."""
    arrays, meta = _npz_arrays(path)

    def edit(**changes: Any) -> dict[str, np.ndarray]:
        return {**arrays, "metadata": np.array(json.dumps({**meta, **changes}))}

    return arrays, meta, edit


def _priors_cases() -> dict[str, tuple[dict[str, np.ndarray], str]]:
    arrays, meta, with_meta = _with_meta(PRIORS)

    action0 = meta["actions"][0]
    tiny = np.eye(20) * 1e-30
    skew = arrays["pose_change_cov"].copy()
    skew[0, 1] += 1.0
    return {
        "sigma2-tiny": (with_meta(actions=[{**action0, "sigma2": 1e-300}, *meta["actions"][1:]]), "sigma2"),
        "sigma2-zero": (with_meta(actions=[{**action0, "sigma2": 0.0}, *meta["actions"][1:]]), "sigma2"),
        "pose-sigma2-tiny": (with_meta(pose_prior={**meta["pose_prior"], "sigma2": 1e-300}), "sigma2"),
        "cov-tiny": ({**arrays, "pose_change_cov": tiny}, "singular"),
        "cov-asymmetric": ({**arrays, "pose_change_cov": skew}, "symmetric"),
        "cov-negative": ({**arrays, "pose_global_change_cov": -np.eye(6)}, "semi-definite"),
        "eigenposes-1e30": ({**arrays, "action0_eigenposes": arrays["action0_eigenposes"] * 1e32}, "beyond"),
        "n_components-string": (with_meta(actions=[{**action0, "n_components": "4"}, *meta["actions"][1:]]),
                                "n_components"),
        "n_frames-float": (with_meta(n_frames=30.5), "n_frames"),
        "training-int": (with_meta(training=5), "training"),
        "training-entries": (with_meta(training=[1, 2]), "training[0]"),
        "settings-list": (with_meta(settings=[1]), "settings"),
        "code_version-list": (with_meta(code_version=["a", "b"]), "code_version"),
        "em-list": (with_meta(actions=[{**action0, "em": [1]}, *meta["actions"][1:]]), "em"),
        "calibration-strings": (with_meta(pose_prior={**meta["pose_prior"], "calibration": {"pooled": {"a": "x"}}}),
                                "calibration"),
        "key_phases-dict": (with_meta(key_phases={"a": 1}), "key_phases"),
        "name-int": (with_meta(actions=[{**action0, "name": 7}, *meta["actions"][1:]]), "name"),
    }


def _shape_cases() -> dict[str, tuple[dict[str, np.ndarray], str]]:
    arrays, meta, with_meta = _with_meta(SHAPE_MODEL)

    return {
        "code_version-list": (with_meta(code_version=[["a"], ["b", "c", "d"]]), "code_version"),
        "settings-list": (with_meta(settings=[1, 2]), "settings"),
        "size_from-string": (with_meta(settings={**meta["settings"], "size_from": 5}), "size_from"),
        "min-std-string": (with_meta(settings={**meta["settings"], "min_log_size_std": "x"}), "min_log_size_std"),
        "training-dict": (with_meta(training={"a": 1}), "training"),
        "training-entries": (with_meta(training=["x"]), "training[0]"),
        "variances-tiny": ({**arrays, "variances": arrays["variances"] * 1e-300}, "variance"),
        "precision-negative": ({**arrays, "finger_precision": -arrays["finger_precision"]}, "positive definite"),
        "mean-1e30": ({**arrays, "mean": arrays["mean"] * 1e30}, "beyond"),
    }


MODEL_CASES = {("priors", name): case for name, case in _priors_cases().items()}
MODEL_CASES.update({("shape", name): case for name, case in _shape_cases().items()})


@pytest.mark.parametrize("kind,name", sorted(MODEL_CASES))
def test_model_file_values_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], sample: Path,
                                       kind: str, name: str) -> None:
    arrays, word = MODEL_CASES[kind, name]
    path = tmp_path / f"{name}.npz"
    fuzz._npz(path, arrays)
    if kind == "priors":
        info = ["train", "--info", str(path)]
        run = ["--tracker", "pf", "--priors", str(path)]
    else:  # a plain pf-free run loads the shape model for the recovery's finger prior
        info = ["train-shape", "--info", str(path)]
        run = ["--tracker", "pf-free", "--shape-model", str(path)]
    refused(capsys, replay_main, info, path, word)
    refused(capsys, replay_main, ["run", str(sample), *run, "--frames", "0:5", "--no-rrd", "--out",
                                  str(tmp_path / "r.mcap")], path, word)
    assert not (tmp_path / "r.mcap").exists()


# --- 3. run files as inputs ------------------------------------------------------------------


def _lineage(run_file: Path) -> dict[str, Any]:
    from handreplay.formats.run_file import read_lineage

    return read_lineage(run_file)


LINEAGES: dict[str, tuple[Callable[[dict[str, Any]], Any], str]] = {
    "list": (lambda lineage: [lineage], "not a JSON object"),
    "other-format": (lambda lineage: {**lineage, "format": "someone.else"}, "this code reads handreplay.run version 1"),
    "future-version": (lambda lineage: {**lineage, "format_version": 2}, "newer than this code"),
    "version-string": (lambda lineage: {**lineage, "format_version": "1"}, "format_version"),
    "no-frames": (lambda lineage: {k: v for k, v in lineage.items() if k != "frames"}, "frames missing"),
    "frames-backwards": (lambda lineage: {**lineage, "frames": [9, 2]}, "frames"),
    "settings-list": (lambda lineage: {**lineage, "settings": [1]}, "settings"),
    "input-string": (lambda lineage: {**lineage, "input": "x.mcap"}, "input"),
    "seed-float": (lambda lineage: {**lineage, "seed": 1.5}, "seed"),
    "shape-list": (lambda lineage: {**lineage, "shape": [1]}, "shape"),
    "subject-int": (lambda lineage: {**lineage, "input": {**lineage["input"], "subject": 3}}, "input.subject"),
    "deep": (lambda lineage: None, "nested"),
}


def _run_commands(path: Path, out: Path) -> list[tuple[Callable[[list[str]], int], list[str]]]:
    return [
        (recorder_main, ["info", str(path)]),
        (replay_main, ["view", str(path), "--out", str(out / "v.rrd")]),
        (replay_main, ["eval", str(path)]),
        (replay_main, ["diff", str(path), str(path)]),
        (replay_main, ["lineage", str(path)]),
    ]


@pytest.mark.parametrize("name", sorted(LINEAGES))
def test_run_lineage_is_checked_by_every_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str], run_file: Path,
                                                name: str) -> None:
    edit, word = LINEAGES[name]
    value = DEEP if name == "deep" else json.dumps(edit(_lineage(run_file)))
    path = tmp_path / f"{name}.mcap"
    fuzz.rewrite(run_file.read_bytes(), path, metadata=(S.METADATA_RUN, "lineage", value))
    for main, argv in _run_commands(path, tmp_path):
        refused(capsys, main, argv, path, word)
    assert not (tmp_path / "v.rrd").exists()


def _estimate_edit(edit: Callable[[Any], None]) -> Callable[[bytes], bytes]:
    from handreplay.schemas.v1 import handreplay_pb2 as pb

    def apply(data: bytes) -> bytes:
        message = pb.TrackerEstimate.FromString(data)
        edit(message)
        return message.SerializeToString()
    return apply


def _set_array(field: str, values: np.ndarray) -> Callable[[Any], None]:
    def edit(message: Any) -> None:
        getattr(message, field).dtype, getattr(message, field).data = values.dtype.str, values.tobytes()
    return edit


ESTIMATES: dict[str, tuple[Callable[[Any], None], str]] = {
    "nan-pose": (_set_array("pose", np.full(27, np.nan)), "non-finite values"),
    "huge-joints": (_set_array("joints", np.full(63, 1e300)), "beyond +-1e+100"),
    "int-joints": (_set_array("joints", np.zeros(63, np.int64)), "dtype '<i8'"),
    "unknown-model": (lambda m: setattr(m, "model", "moonwalk"), "names model 'moonwalk'"),
    "phase-5": (lambda m: setattr(m, "phase", 5.0), "phase 5"),
}


@pytest.mark.parametrize("name", sorted(ESTIMATES))
def test_run_estimates_the_writer_never_writes_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                           run_file: Path, name: str) -> None:
    """Issue 23 re-audit (benchmarks/audit_cli.py): one crafted estimate in a valid run was drawn by `view`,
    scored by `eval` (int joints, a model the run lacks, phase 5) or a traceback of `diff` (joints of 1e300 m)."""
    edit, word = ESTIMATES[name]
    path = tmp_path / f"{name}.mcap"
    fuzz.rewrite(run_file.read_bytes(), path, message_edit=(S.TOPIC_RUN_ESTIMATE, 3, _estimate_edit(edit)))
    for main, argv in _run_commands(path, tmp_path)[1:4]:
        refused(capsys, main, argv, path, "frame 3", word)
    assert not (tmp_path / "v.rrd").exists()


def test_the_run_writer_refuses_what_readers_refuse(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                    sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from handreplay.formats.run_file import MAX_MAGNITUDE
    from handreplay.replay import runner

    real = runner.check_estimate

    def far(estimate: Any, index: int) -> None:  # a finite estimate far beyond any hand (the runner passes it)
        real(estimate, index)
        if index == 4:
            object.__setattr__(estimate, "joints", np.full((21, 3), 10 * MAX_MAGNITUDE))

    monkeypatch.setattr(runner, "check_estimate", far)
    out = tmp_path / "r.mcap"
    refused(capsys, replay_main, ["run", str(sample), "--tracker", "lm-free", "--frames", "0:8", "--no-rrd",
                                  "--out", str(out)], sample, "frame 4", "beyond +-1e+100", "nothing written")
    assert not out.exists()


@pytest.mark.parametrize("topics", [(S.TOPIC_RUN_ESTIMATE,), (S.TOPIC_RUN_ESTIMATE, S.TOPIC_RUN_DECISION)])
def test_duplicated_run_messages_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], run_file: Path,
                                             topics: tuple[str, ...]) -> None:
    path = tmp_path / "dup.mcap"
    fuzz.duplicate_messages(run_file.read_bytes(), path, topics)
    for main, argv in _run_commands(path, tmp_path)[1:4]:
        refused(capsys, main, argv, path, "two messages for frame")


def test_summary_of_the_wrong_type_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              run_file: Path) -> None:
    path = tmp_path / "summary.mcap"
    fuzz.rewrite(run_file.read_bytes(), path, metadata=(S.METADATA_RUN_SUMMARY, "json", '{"frames": "many"}'))
    for main, argv in _run_commands(path, tmp_path)[:4]:
        refused(capsys, main, argv, path, "summary")


# --- 4. deep and huge JSON -------------------------------------------------------------------


def test_json_limits() -> None:
    assert json_limits.depth('{"a": [[1], "[[[["], "b": {"c": "\\"[["}}') == 3
    assert json_limits.loads('{"a": [1, 2]}', "x", None) == {"a": [1, 2]}
    with pytest.raises(InputError, match="nested 100000 levels deep"):
        json_limits.loads(DEEP, "metadata", Path("f.npz"))
    with pytest.raises(InputError, match="f.npz: metadata is not valid JSON"):
        json_limits.loads("[1,", "metadata", Path("f.npz"))
    with pytest.raises(InputError, match="above the cap"):
        json_limits.check(" " * (json_limits.MAX_BYTES + 1), "metadata", None)


@pytest.mark.parametrize("record,key", [(S.METADATA_GENERATOR, "json"), (S.METADATA_SEQUENCE, "executions"),
                                        (S.METADATA_SEQUENCE, "actions")])
def test_deep_recording_metadata_is_refused_by_every_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                            sample: Path, record: str, key: str) -> None:
    path = tmp_path / "deep.mcap"
    fuzz.rewrite(sample.read_bytes(), path, metadata=(record, key, DEEP))
    commands = [*_reads(path, tmp_path),
                (replay_main, ["train", str(path), "--out", str(tmp_path / "p.npz"), "--components", "1"])]
    for main, argv in commands:
        refused(capsys, main, argv, path, "nested")


def test_deep_model_metadata_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for source, command in ((PRIORS, "train"), (SHAPE_MODEL, "train-shape")):
        arrays, _ = _npz_arrays(source)
        path = tmp_path / f"deep-{source.name}"
        fuzz._npz(path, {**arrays, "metadata": np.array(DEEP)})
        refused(capsys, replay_main, [command, "--info", str(path)], path, "nested")


def test_dataset_commit_names_a_recording_with_deep_metadata(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                            sample: Path) -> None:
    root = tmp_path / "data"
    root.mkdir()
    (root / "good.mcap").write_bytes(sample.read_bytes())
    fuzz.rewrite(sample.read_bytes(), root / "deep.mcap", metadata=(S.METADATA_GENERATOR, "json", DEEP))
    capsys.readouterr()
    # refused with the one line that says which recording and how to go on (fix it or ignore it)
    assert recorder_main(["dataset", "commit", "--root", str(root), "-m", "first"]) == 2
    err = one_line_error(capsys)
    assert "deep.mcap" in err and "nested" in err and "ignore" in err


# --- the fuzzer's class ----------------------------------------------------------------------


def test_fuzzer_hostile_values_class_finds_nothing(tmp_path: Path) -> None:
    tally = fuzz.fuzz(tmp_path, cases=0, seed=3, classes=("hostile values",))
    counts = tally.per_class["hostile values"]
    assert not tally.failures, "\n".join(tally.failures[:5])
    assert counts.cases >= 30 and counts.clean_errors > counts.ok


def test_recover_says_where_an_invalid_frame_stopped_it(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                        base: Any) -> None:
    labels = list(base.labels)
    labels[3] = "jazz_hands"
    path = _hostile(tmp_path / "label.mcap", dataclasses.replace(base, labels=labels))
    capsys.readouterr()
    assert replay_main(["recover", str(path), str(tmp_path / "out.mcap")]) == 3  # lossy: 3 frames kept
    out = capsys.readouterr()
    assert "LOSSY" in out.out + out.err and "jazz_hands" in out.out + out.err


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the means of empty series, which are the point
def test_diff_prints_a_figure_that_does_not_exist_as_such(run_file: Path) -> None:
    """A comparison where a figure has no value (no finite error of B, no frame where both errors exist, a
    distance that is not finite) prints "n/a" for it rather than failing on a float format of None."""
    from handreplay.replay.diff import diff_runs, format_diff

    diff = diff_runs(run_file, run_file)
    nan = np.full(len(diff.frames), np.nan)
    broken = dataclasses.replace(diff, error_a_mm=np.where(np.arange(len(nan)) == 0, 1.0, np.nan), error_b_mm=nan,
                                 difference_mm=np.where(np.arange(len(nan)) == 0, np.inf, 0.0))
    summary = broken.summary()
    assert summary["error_mm"]["b"] is None and summary["error_mm"]["b_worse_share"] is None
    assert summary["difference_mm"]["mean"] is None
    text = format_diff(broken)
    assert "B n/a mm" in text and "B worse on n/a% of frames" in text and "n/a mm apart on average" in text
    assert "A 1.00 mm" in text  # the figures that exist are still printed
