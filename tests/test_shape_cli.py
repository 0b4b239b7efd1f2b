"""`replay run --shape` and `replay train-shape`: which shape a run uses, and that the run file says so."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from support import one_line_error

from handreplay.formats.recording import HAND_SHAPE_DEFAULT, HAND_SHAPE_TRUTH, shape_is_ground_truth
from handreplay.formats.recording_io import read_recording, write_recording
from handreplay.formats.run_file import read_run
from handreplay.formats.shape_file import load_shape_model
from handreplay.replay.cli import main as replay_main
from handreplay.tracking.hand_model import default_shape, forward_kinematics

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"
MODEL = ROOT / "recordings" / "shape_model.npz"


@pytest.fixture(scope="module")
def detector_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's keypoints as a detector would leave them: no ground truth, the default hand as shape."""
    rec = read_recording(DEMO)
    info = dataclasses.replace(rec.info, source="mediapipe", subject="someone", hand_shape=HAND_SHAPE_DEFAULT,
                               executions=[], actions=[])
    clip = dataclasses.replace(rec, keypoints=rec.keypoints[:90], timestamps_ns=rec.timestamps_ns[:90],
                               shape=default_shape(), poses=None, joints=None, labels=None, phase=None,
                               fit_residual=None, info=info)
    path = tmp_path_factory.mktemp("clip") / "clip.mcap"
    write_recording(path, clip)
    return path


def _run(out: Path, recording: Path, *extra: str) -> Path:
    argv = ["run", str(recording), "--tracker", "lm-free", "--out", str(out), "--no-rrd", "--no-timings", *extra]
    assert replay_main(argv) == 0
    return out


def test_a_recording_says_whether_its_shape_is_measured(detector_clip: Path) -> None:
    clip = read_recording(detector_clip)
    assert clip.info.hand_shape == HAND_SHAPE_DEFAULT and not shape_is_ground_truth(clip.info, clip.shape)
    demo = read_recording(DEMO)  # written before the key: a shape other than the default hand is measured
    assert demo.info.hand_shape is None and shape_is_ground_truth(demo.info, demo.shape)
    unsaid = dataclasses.replace(clip.info, hand_shape=None)
    assert not shape_is_ground_truth(unsaid, default_shape())
    assert shape_is_ground_truth(dataclasses.replace(clip.info, hand_shape=HAND_SHAPE_TRUTH), default_shape())


def test_a_detector_clip_gets_an_estimated_shape_and_the_run_records_each_change(tmp_path: Path,
                                                                                detector_clip: Path) -> None:
    run = read_run(_run(tmp_path / "clip.run.mcap", detector_clip))
    lineage = run.lineage
    assert lineage["shape"]["source"] == "estimate" and lineage["shape"]["recording_shape"] == HAND_SHAPE_DEFAULT
    assert lineage["shape"]["model"]["path"].endswith("shape_model.npz")
    assert lineage["settings"]["shape"]["source"] == "estimate"
    model = load_shape_model(MODEL).model
    first, *updates = run.shapes
    assert first.frame == run.frames[0] and first.source == "estimate"
    assert first.hand_length == pytest.approx(np.exp(model.log_size_mean_))
    assert len(updates) >= 2 and all(u.frames > 0 for u in updates)
    assert run.summary["shape"] == {"source": "estimate", "hand_length_mm": pytest.approx(1000 * first.hand_length),
                                    "updates": len(updates)}
    # Every frame's joints are its pose under the shape in use on that frame.
    changes = {r.frame: r.shape for r in run.shapes}
    shape = None
    for frame, pose, joints in zip(run.frames, run.poses, run.joints, strict=True):
        shape = changes.get(int(frame), shape)
        assert np.allclose(forward_kinematics(pose, shape), joints, atol=1e-12)
    # The size is the prior's in every update: one camera cannot see it.
    assert all(u.hand_length == pytest.approx(first.hand_length) for u in updates)


def test_shape_options_choose_and_size_the_shape(tmp_path: Path) -> None:
    demo = read_recording(DEMO)
    truth = read_run(_run(tmp_path / "truth.run.mcap", DEMO, "--frames", "0:20"))
    assert [(r.source, r.hand_length) for r in truth.shapes] == [("recording", pytest.approx(demo.shape.hand_length()))]
    default = read_run(_run(tmp_path / "default.run.mcap", DEMO, "--frames", "0:20", "--shape", "default"))
    assert [r.source for r in default.shapes] == ["default"]
    assert default.shapes[0].hand_length == pytest.approx(default_shape().hand_length())
    sized = read_run(_run(tmp_path / "sized.run.mcap", DEMO, "--frames", "0:40", "--shape", "estimate",
                          "--hand-length", "204.5"))
    assert len(sized.shapes) >= 2 and all(r.hand_length == pytest.approx(0.2045) for r in sized.shapes)
    assert sized.lineage["shape"]["hand_length_m"] == pytest.approx(0.2045)
    assert len({truth.lineage["run_id"], default.lineage["run_id"], sized.lineage["run_id"]}) == 3
    again = read_run(_run(tmp_path / "again.run.mcap", DEMO, "--frames", "0:40", "--shape", "estimate",
                          "--hand-length", "204.5"))
    assert (tmp_path / "again.run.mcap").read_bytes() == (tmp_path / "sized.run.mcap").read_bytes()
    assert again.lineage["run_id"] == sized.lineage["run_id"]


@pytest.mark.parametrize(("extra", "message"), [
    (["--shape", "recording", "--hand-length", "180"], "needs --shape estimate"),
    (["--hand-length", "20"], "50 to 400 mm"),
    (["--shape", "estimate", "--shape-model", "missing.npz"], "no such shape-model file"),
])
def test_bad_shape_options_exit_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str],
                                                message: str) -> None:
    argv = ["run", str(DEMO), "--tracker", "lm-free", "--out", str(tmp_path / "x.run.mcap"), "--no-rrd", *extra]
    assert replay_main(argv) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "x.run.mcap").exists()


def test_train_shape_is_deterministic_skips_placeholder_shapes_and_summarises(tmp_path: Path, detector_clip: Path,
                                                                             capsys: pytest.CaptureFixture[str]) -> None:
    train = ROOT / "recordings" / "train"
    args = ["train-shape", str(train), str(detector_clip), "--components", "3", "--code-version", "test"]
    assert replay_main([*args, "--out", str(tmp_path / "a.npz")]) == 0
    assert "skipping" in capsys.readouterr().err
    assert replay_main([*args, "--out", str(tmp_path / "b.npz")]) == 0
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    file = load_shape_model(tmp_path / "a.npz")
    assert file.model.n_subjects_ == 6 and file.model.components_.shape == (3, 48)
    assert [t["name"] for t in file.training] == sorted(p.name for p in train.glob("*.mcap"))
    capsys.readouterr()
    assert replay_main(["train-shape", "--info", str(tmp_path / "a.npz")]) == 0
    assert "6 shapes of 6 subjects" in capsys.readouterr().out
    assert replay_main(["train-shape", str(detector_clip), "--out", str(tmp_path / "c.npz")]) == 2
    err = capsys.readouterr().err  # the note that the clip was skipped, then the error
    assert "Traceback" not in err and "at least 2 training shapes" in err.splitlines()[-1]
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert replay_main(["train-shape", "--info", str(tmp_path / "junk.npz")]) == 2
    assert "not a shape-model file" in one_line_error(capsys)


def test_the_bundled_shape_model_is_the_documented_one() -> None:
    file = load_shape_model(MODEL)
    m = file.model
    assert m.components_.shape == (48, 48) and m.n_learnt_ == 12 and m.n_subjects_ == 13
    assert 0.003 < np.sqrt(m.noise_variance_) < 0.005  # the held-out residual, hand lengths (docs/SHAPE.md)
    subjects = {t["subject"] for t in file.training}
    assert subjects == {f"subject-0{i}" for i in range(1, 8)} | {f"synth-s0{i}" for i in range(6)}
    assert file.code_version == {"handreplay": "0.1.0"}
    assert file.finger_prior is not None and file.finger_prior.quantile == 0.999
