"""Issue 23, classes 7 and 10: sizes with a bound, values never silently reinterpreted."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import load_fuzz, one_line_error

from handreplay.replay.cli import main as replay_main
from handreplay.replay.runner import MAX_SEED

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.mark.parametrize("argv, words", [
    (["run", str(DEMO), "--particles", "1000000000"], "--particles must be at most 100,000"),
    (["run", str(DEMO), "--particles", "20000000"], "--particles must be at most 100,000"),
    (["run", str(DEMO), "--seed", str(2**70)], "unsigned 32-bit"),
    (["run", str(DEMO), "--seed", str(MAX_SEED + 1)], "unsigned 32-bit"),
    (["run", str(DEMO), "--occlude", "drop=0.4,drop=0.5"], "'drop' is given twice"),
    (["run", str(DEMO), "--occlude", "fingers=0.1:5,drop=0.2,fingers=0.3:5"], "'fingers' is given twice"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--seeds", f"0,{2**70}"], "unsigned 32-bit"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--particles", "20000000"], "--particles must be at most 100,000"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--occlude", "drop=0.4,drop=0.5"], "'drop' is given twice"),
    (["train", str(DEMO), "--out", "{tmp}/p.npz", "--seed", str(2**70)], "unsigned 32-bit"),
    # detector errors beyond what float32 keypoints hold (1e308 px overflowed to inf: a traceback in the tracker)
    (["run", str(DEMO), "--corrupt", "jitter=1e308"], "at most 10000 px"),
    (["run", str(DEMO), "--corrupt", "outliers=0.5:1e300-1e301"], "<= 10000"),
])
def test_values_out_of_range_or_repeated_are_refused(tmp_path: Path, argv: list[str], words: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] == "run":
        argv += ["--no-rrd", "--out", str(tmp_path / "r.mcap")]
    assert replay_main(argv) == 2
    assert words in one_line_error(capsys)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


def test_the_largest_seed_and_repeated_list_terms_are_accepted(tmp_path: Path) -> None:
    out = tmp_path / "r.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "0:5", "--seed", str(MAX_SEED),
                        "--occlude", "blackout=1-2,blackout=3-4", "--no-rrd", "--out", str(out)]) == 0


PRIORS = ROOT / "recordings" / "priors.npz"


def _priors_with(tmp_path: Path, name: str, edit) -> Path:
    from dataclasses import replace

    from handreplay.formats.priors_file import load_priors, save_priors

    priors = load_priors(PRIORS)
    path = tmp_path / name
    save_priors(path, replace(priors, actions=edit(priors.actions)))
    return path


def test_priors_with_too_many_actions_or_an_action_named_free_name_the_file(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    from dataclasses import replace

    from handreplay.formats.priors_file import load_priors

    first = next(iter(load_priors(PRIORS).actions.values()))
    many = _priors_with(tmp_path, "many.npz", lambda acts: {f"a{i}": replace(first, name=f"a{i}") for i in range(256)})
    free = _priors_with(tmp_path, "free.npz", lambda acts: {("free" if i == 0 else k): (replace(v, name="free")
                                                            if i == 0 else v) for i, (k, v) in enumerate(acts.items())})
    for path, words in ((many, "256 actions; at most 50"), (free, "may not be called 'free'")):
        for argv in (["run", str(DEMO), "--priors", str(path), "--tracker", "pf", "--frames", "0:3", "--no-rrd",
                      "--out", str(tmp_path / "r.mcap")], ["train", "--info", str(path)]):
            assert replay_main(argv) == 2
            err = one_line_error(capsys)
            assert f"{path}: " in err and words in err, err


def test_recover_names_the_input_when_no_frame_is_complete(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    fuzz = load_fuzz()

    rec = fuzz.small_recording()
    keypoints = rec.keypoints.copy()
    keypoints[0, :, 2] = 7.0  # the first frame does not decode: no complete frame at all
    broken = tmp_path / "broken.mcap"
    fuzz._unvalidated(broken, dataclasses.replace(rec, keypoints=keypoints))
    out = tmp_path / "out.mcap"
    assert replay_main(["recover", str(broken), str(out)]) == 1
    err = one_line_error(capsys)
    assert err.startswith(f"replay recover: error: {broken}: ") and "no complete frame" in err, err
    assert not out.exists()


def test_recorder_info_refuses_a_recording_with_every_frame_twice(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from collections import Counter

    from mcap.reader import make_reader
    from mcap.writer import Writer

    from handreplay.recorder.cli import main as recorder_main

    path = tmp_path / "twice.mcap"
    with open(DEMO, "rb") as source, open(path, "wb") as f:
        counts = Counter(c.topic for _s, c, _m in make_reader(source).iter_messages())
        source.seek(0)
        reader = make_reader(source)
        writer = Writer(f, chunk_size=8192)
        writer.start(profile="", library="twice")
        for record in reader.iter_metadata():  # the frame count doubled too: only the log times tell
            values = dict(record.metadata)
            if record.name == "handreplay.recording":
                values["n_frames"] = str(2 * int(values["n_frames"]))
            writer.add_metadata(record.name, values)
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.id not in channels:
                sid = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid)
            for _ in range(2 if counts[channel.topic] > 1 else 1):
                writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                                   message.sequence)
        writer.finish()
    assert recorder_main(["info", str(path)]) == 2
    err = one_line_error(capsys)
    assert str(path) in err and "two messages at log time" in err, err
    assert replay_main(["view", str(path), "--out", str(tmp_path / "v.rrd")]) == 2
    assert "two messages at log time" in one_line_error(capsys)


@pytest.mark.parametrize("name", ["../escape", "a/b", "", "x.y", "naïve"])
def test_an_experiment_name_that_is_not_a_plain_identifier_is_refused(tmp_path: Path, name: str) -> None:
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    from experiment_grid import load_config

    from handreplay.common.errors import InputError

    path = tmp_path / "x.toml"
    path.write_text(f'[[experiment]]\nname = "{name}"\nrecordings = ["recordings/demo.mcap"]\n', encoding="utf-8")
    with pytest.raises(InputError, match="not a plain identifier"):
        load_config(path)


def test_live_recording_options_out_of_range_are_refused_before_any_frame(tmp_path: Path) -> None:
    """``recorder live --jpeg-quality 1000`` and ``--min-detection-confidence 2`` (or NaN) were taken as given
    (OpenCV clamps the one, MediaPipe takes any float): refused, as ``recorder video`` refuses the quality."""
    from handreplay.common.errors import InputError
    from handreplay.recorder.importers.video import mediapipe_detector
    from handreplay.recorder.live import LiveOptions, record_live

    for quality in (1000, -5):
        with pytest.raises(InputError, match="--jpeg-quality must be in 0..100"):
            record_live(str(tmp_path / "missing.avi"), tmp_path / "live.mcap", lambda rgb: [],
                        LiveOptions(jpeg_quality=quality))
    assert not list(tmp_path.iterdir())
    for confidence in (2.0, -0.1, float("nan")):
        with pytest.raises(InputError, match="--min-detection-confidence must be a fraction"):
            mediapipe_detector(False, min_detection_confidence=confidence)


def test_stb_intrinsics_with_skew_are_refused_not_dropped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A K_left with skew became a recording's skew-free camera without a word: every keypoint misplaced."""
    import numpy as np

    from handreplay.recorder.cli import main as recorder_main
    from handreplay.tracking.hand_model import default_shape, forward_kinematics, neutral_pose

    joints = forward_kinematics(np.tile(neutral_pose((0.1, 0.0, 0.66)), (4, 1)), default_shape())
    K = np.array([[822.79, 5.0, 318.47], [0.0, 822.79, 250.31], [0.0, 0.0, 1.0]])
    npz = tmp_path / "skew.npz"
    np.savez(npz, joints=joints, K_left=K, image_size=np.array([640, 480]))
    capsys.readouterr()
    assert recorder_main(["import", "stb", str(npz), "--out", str(tmp_path / "out.mcap")]) == 2
    err = one_line_error(capsys)
    assert "skew.npz" in err and "no skew" in err
    assert not (tmp_path / "out.mcap").exists()
