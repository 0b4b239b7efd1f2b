"""``recorder synth``: files it writes, byte-identical regeneration, user errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handreplay.formats.recording_io import read_recording, recording_equal
from handreplay.recorder.cli import main
from handreplay.recorder.synth.generator import SynthSettings, generate_sequence, make_subject
from handreplay.recorder.synth.presets import PRESETS, SAMPLES

REPO = Path(__file__).resolve().parent.parent
SMALL = ["--subjects", "1", "--executions-per-action", "1", "--free-frames", "5,8"]


def _synth(*args: str) -> int:
    return main(["synth", *args])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.mcap"))}


def test_directory_output_round_trips_through_read_recording(tmp_path):
    out = tmp_path / "set"
    assert _synth("--actions", "tripod,hook", "--subjects", "2", "--first-subject", "4", "--seed", "5",
                  "--free-frames", "5,10", "--out", str(out)) == 0
    assert sorted(p.name for p in out.iterdir()) == ["synth-s04.mcap", "synth-s05.mcap"]
    for index in (4, 5):
        read = read_recording(out / f"synth-s{index:02d}.mcap")
        assert read.info.subject == f"synth-s{index:02d}" and read.info.generator["seed"] == 5
        assert set(read.labels) == {"free", "tripod", "hook"}
        # The file holds exactly what the generator makes for these options.
        settings = SynthSettings(free_frames=(5, 10))
        expected = generate_sequence(make_subject(5, index, settings), ["tripod", "hook"],
                                     extra_info={"preset": "custom"})
        assert recording_equal(read, expected)


def test_single_file_output(tmp_path):
    out = tmp_path / "one.mcap"
    assert _synth("--actions", "spherical", "--seed", "3", "--out", str(out)) == 0
    read = read_recording(out)
    assert [ex.action for ex in read.info.executions] == ["spherical"]
    assert np.isnan(read.phase[0]) and read.labels[0] == "free"


def test_samples_regenerate_byte_identically_and_depend_on_the_seed(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, "0"), (b, "0"), (c, "1")):
        assert _synth("--preset", "samples", *SMALL, "--seed", seed, "--out", str(out)) == 0
    files_a, files_b, files_c = _files(a), _files(b), _files(c)
    assert sorted(files_a) == ["demo.mcap", "train/synth-s00.mcap"]
    assert files_a == files_b
    assert files_a.keys() == files_c.keys() and all(files_a[k] != files_c[k] for k in files_a)


def _assert_same_content(path_a: Path, path_b: Path) -> None:
    """Same recording up to float rounding: numpy's vectorised sin/cos may differ in the
    last bit between CPUs, so bundled files are compared by value, not by bytes."""
    a, b = read_recording(path_a), read_recording(path_b)
    assert a.labels == b.labels and a.info == b.info and a.camera == b.camera
    assert np.array_equal(a.timestamps_ns, b.timestamps_ns)
    assert np.array_equal(a.phase, b.phase, equal_nan=True)
    for name in ("poses", "joints"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-9), name
    assert np.allclose(a.keypoints, b.keypoints, rtol=0, atol=1e-3)
    assert np.allclose(a.shape.bone_lengths, b.shape.bone_lengths, rtol=0, atol=1e-12)


def test_bundled_samples_are_what_the_documented_command_writes(tmp_path):
    bundled = REPO / "recordings"
    if not (bundled / "demo.mcap").exists():
        pytest.skip("recordings/ not generated")
    # The whole command is `recorder synth --preset samples --out recordings --force`;
    # regenerating the demo and one training subject keeps this test fast.
    assert _synth("--preset", "demo", "--out", str(tmp_path / "demo.mcap")) == 0
    _assert_same_content(tmp_path / "demo.mcap", bundled / "demo.mcap")
    assert _synth("--preset", "train", "--subjects", "1", "--first-subject", "2", "--out", str(tmp_path / "train")) == 0
    _assert_same_content(tmp_path / "train" / "synth-s02.mcap", bundled / "train" / "synth-s02.mcap")
    expected = {"demo.mcap"} | {f"train/synth-s{i:02d}.mcap" for i in range(PRESETS["train"].subjects)}
    # recordings/samples/ holds the importers' sample inputs (recordings/samples/make_samples.py, test_samples.py).
    assert {rel for rel in _files(bundled) if not rel.startswith("samples/")} == expected
    assert [rel for rel, _ in SAMPLES] == ["demo.mcap", "train"]


def test_existing_output_is_refused_without_force_and_replaced_with_it(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    assert _synth("--actions", "hook", "--out", str(out)) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert _synth("--actions", "hook", "--seed", "9", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err and str(out) in err
    assert out.read_bytes() == before
    assert _synth("--actions", "hook", "--seed", "9", "--out", str(out), "--force") == 0
    assert out.read_bytes() != before


@pytest.mark.parametrize(
    "args, message",
    [
        (["--actions", "tripod,juggle"], "unknown action 'juggle'"),
        (["--actions", ","], "no action"),
        (["--actions", "tripod,tripod"], "twice"),
        (["--subjects", "0"], "--subjects: must be >= 1"),
        (["--subjects", "two"], "--subjects: expected an integer"),
        (["--seed", "-1"], "--seed: must be >= 0"),
        (["--executions-per-action", "0"], "--executions-per-action"),
        (["--free-frames", "10,5"], "below MIN"),
        (["--free-frames", "1"], "--free-frames: must be >= 2"),
        (["--free-frames", "1,2,3"], "MIN or MIN,MAX"),
        (["--preset", "huge"], "unknown preset"),
    ],
)
def test_bad_options_exit_2_with_one_line(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert _synth(*args, "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.startswith("recorder: error: ") and err.count("\n") == 1 and message in err
    assert not out.exists()


def test_output_kind_errors(tmp_path, capsys):
    assert _synth("--subjects", "2", "--out", str(tmp_path / "two.mcap")) == 2
    assert "one subject" in capsys.readouterr().err
    assert _synth("--preset", "samples", "--out", str(tmp_path / "s.mcap")) == 2
    assert "must be a directory" in capsys.readouterr().err
    plain = tmp_path / "plain"
    plain.write_text("x")
    assert _synth("--out", str(plain)) == 2
    assert "not a directory" in capsys.readouterr().err
    assert not (tmp_path / "two.mcap").exists() and not (tmp_path / "s.mcap").exists()


def test_nothing_is_written_when_one_of_several_outputs_exists(tmp_path):
    out = tmp_path / "set"
    out.mkdir()
    (out / "synth-s01.mcap").write_bytes(b"keep")
    assert _synth("--subjects", "2", *SMALL[2:], "--out", str(out)) == 2
    assert sorted(p.name for p in out.iterdir()) == ["synth-s01.mcap"]
    assert (out / "synth-s01.mcap").read_bytes() == b"keep"


def test_help_documents_out_presets_and_actions(capsys):
    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = capsys.readouterr().out
    for word in ("--out", "synth-sNN.mcap", "samples", "power_cylinder", "lateral_key", "--force"):
        assert word in text
