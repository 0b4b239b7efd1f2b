"""`replay train` from the command line, on synthetic recordings."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from recorder.mcap_io import write_recording
from recorder.recording import FREE_LABEL
from recorder.synth.generator import generate_sequence, make_subjects
from replay.cli import main
from replay.priors import load_priors

ACTIONS = ("power_cylinder", "precision_pinch")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("train")
    paths = []
    for subject in make_subjects(11, 3):
        path = folder / f"{subject.name}.mcap"
        write_recording(path, generate_sequence(subject, ACTIONS, executions_per_action=2), annotations=False)
        paths.append(path)
    return paths


def _run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_train_and_info(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    out_path = tmp_path / "priors.npz"
    rc, out, _ = _run(capsys, "train", recordings[0].parent, "--out", out_path, "--components", 2, "--code-version", "x")
    assert rc == 0 and out_path.is_file()
    priors = load_priors(out_path)
    assert sorted(priors.actions) == sorted(ACTIONS)
    assert all(a.n_executions == 6 and a.model.n_components == 2 for a in priors.actions.values())
    assert sorted(t["sha256"] for t in priors.training) == sorted(
        hashlib.sha256(p.read_bytes()).hexdigest() for p in recordings
    )
    assert priors.code_version == {"handreplay": "x"}
    rc, info, _ = _run(capsys, "train", "--info", out_path)
    assert rc == 0
    for name in ACTIONS:
        assert name in info
    for t in priors.training:
        assert t["sha256"] in info
    # identical inputs, files given one by one in another order: identical bytes
    again = tmp_path / "again.npz"
    rc, _, _ = _run(capsys, "train", *reversed(recordings), "--out", again, "--components", 2, "--code-version", "x")
    assert rc == 0 and again.read_bytes() == out_path.read_bytes()


def test_existing_output_needs_force(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    out_path = tmp_path / "priors.npz"
    out_path.write_bytes(b"old")
    rc, _, err = _run(capsys, "train", *recordings, "--out", out_path)
    assert rc == 2 and "exists" in err and len(err.strip().splitlines()) == 1
    assert out_path.read_bytes() == b"old"
    rc, _, _ = _run(capsys, "train", *recordings, "--out", out_path, "--force", "--variance", 0.8)
    assert rc == 0
    p = load_priors(out_path)
    assert all(np.sum(a.explained_variance_ratio) >= 0.8 for a in p.actions.values())


def test_user_errors_exit_2_with_one_line(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_text("not mcap")
    free_only = tmp_path / "free.mcap"
    from recorder.mcap_io import read_recording

    rec = read_recording(recordings[0])
    rec.info.executions = []
    rec.labels = [FREE_LABEL] * rec.n_frames
    write_recording(free_only, rec, annotations=False)
    bad_priors = tmp_path / "bad.npz"
    bad_priors.write_text("x")
    cases = [
        (["train", tmp_path / "missing.mcap", "--out", tmp_path / "o.npz"], "no such file"),
        (["train", junk, "--out", tmp_path / "o.npz"], "junk.mcap"),
        (["train", free_only, "--out", tmp_path / "o.npz"], "no executions"),
        (["train", recordings[0], "--out", tmp_path / "o.npz"], "needs at least 3"),
        (["train", *recordings, "--out", tmp_path / "o.npz", "--components", 5], "needs at least 7"),
        (["train", *recordings], "--out"),
        (["train", "--info", bad_priors], "bad.npz"),
        (["train", "--info", tmp_path / "none.npz"], "no such priors file"),
        (["train", *recordings, "--out", tmp_path / "o.npz", "--frames", 1], "--frames"),
    ]
    for argv, message in cases:
        rc, _, err = _run(capsys, *argv)
        assert rc == 2, argv
        lines = [line for line in err.strip().splitlines() if line.startswith("replay")]
        assert len(lines) == 1 and message in lines[0], (argv, err)
        assert "Traceback" not in err
    assert not (tmp_path / "o.npz").exists()


def test_bundled_priors_are_what_the_documented_command_writes(tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """recordings/priors.npz is the README's rebuild command applied to recordings/train.

    Same training files (by sha256), same settings, and the same models to within rounding
    (BLAS may differ in the last bit between CPUs; bytes are compared on one machine above).
    """
    root = Path(__file__).resolve().parents[1]
    rebuilt = tmp_path / "priors.npz"
    rc, _, err = _run(capsys, "train", root / "recordings" / "train", "--out", rebuilt, "--code-version", "0.1.0")
    assert rc == 0, err
    bundled, fresh = load_priors(root / "recordings" / "priors.npz"), load_priors(rebuilt)
    assert (bundled.training, bundled.settings, bundled.code_version) == (fresh.training, fresh.settings,
                                                                          fresh.code_version)
    assert bundled.actions.keys() == fresh.actions.keys()
    for name, prior in bundled.actions.items():
        other = fresh.actions[name].model
        np.testing.assert_allclose(prior.model.mean, other.mean, rtol=0, atol=1e-9)
        np.testing.assert_allclose(prior.model.W @ prior.model.W.T, other.W @ other.W.T, rtol=0, atol=1e-9)
        np.testing.assert_allclose(prior.model.sigma2, other.sigma2, rtol=1e-9)
