"""`replay train` from the command line, on synthetic recordings."""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np
import pytest
from support import make_recording, write_unvalidated

from handreplay.formats.priors_file import MAX_ACTIONS, load_priors
from handreplay.formats.recording import FREE_LABEL, Execution
from handreplay.formats.recording_io import write_recording
from handreplay.recorder.synth.generator import generate_sequence, make_subjects
from handreplay.replay.cli import main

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
    from handreplay.formats.recording_io import read_recording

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
    assert bundled.pose is not None and fresh.pose is not None
    assert bundled.pose.n_components == fresh.pose.n_components
    np.testing.assert_allclose(bundled.pose.cov, fresh.pose.cov, rtol=0, atol=1e-9)
    np.testing.assert_allclose(bundled.pose.change_cov, fresh.pose.change_cov, rtol=0, atol=1e-12)


def test_same_recording_twice_counts_once(tmp_path: Path, recordings: list[Path],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    folder = recordings[0].parent
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(recordings[1].read_bytes())
    out_path = tmp_path / "p.npz"
    rc, _, err = _run(capsys, "train", folder, folder, copy, "--out", out_path, "--components", 2, "--code-version", "x")
    assert rc == 0, err
    priors = load_priors(out_path)
    assert all(a.n_executions == 6 for a in priors.actions.values())  # not 12 or 14
    assert len(priors.training) == 3
    skipped = [line for line in err.splitlines() if "skipping duplicate" in line]
    assert len(skipped) == 4
    assert f"skipping duplicate {copy} (same content as {recordings[1]})" in err


def test_out_is_checked_before_training(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from handreplay.replay import pipeline

    def fail(*args: object, **kwargs: object) -> None:
        raise AssertionError("trained before checking --out")

    monkeypatch.setattr(pipeline, "train_priors", fail)
    monkeypatch.setattr(pipeline, "sha256_file", fail)
    cases = [
        (tmp_path / "nodir" / "p.npz", "does not exist"),
        (tmp_path, "is a directory"),
        (recordings[0], "output is the input"),
    ]
    existing = tmp_path / "old.npz"
    existing.write_bytes(b"old")
    cases.append((existing, "exists"))
    for out, message in cases:
        rc, _, err = _run(capsys, "train", *recordings, "--out", out)
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, (out, err)
    rc, _, err = _run(capsys, "train", *recordings, "--out", recordings[0], "--force")
    assert rc == 2 and "output is the input" in err
    assert existing.read_bytes() == b"old"


@pytest.mark.parametrize("argv, message", [
    (["--frames", 100000], "--frames must be in 2..200"),
    (["--frames", 201], "--frames must be in 2..200"),
    (["--seed", -1], "--seed must be at least 0"),
])
def test_bad_settings_exit_2_before_reading(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str],
                                            argv: list[object], message: str) -> None:
    rc, out, err = _run(capsys, "train", *recordings, "--out", tmp_path / "p.npz", *argv)
    assert rc == 2 and message in err and "Traceback" not in err and out == ""
    assert not (tmp_path / "p.npz").exists()


def test_info_on_a_recording_says_not_a_priors_file(recordings: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(capsys, "train", "--info", recordings[0])
    assert rc == 2 and f"{recordings[0]}: not a priors file" in err and "pickle" not in err


def test_unconverged_em_is_reported(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str]) -> None:
    out_path = tmp_path / "p.npz"
    rc, out, err = _run(capsys, "train", *recordings, "--out", out_path, "--components", 2, "--max-iter", 2,
                        "--em", "em", "--code-version", "x")
    assert rc == 0
    priors = load_priors(out_path)
    assert all(a.em["converged"] is False for a in priors.actions.values())
    warning = [line for line in err.splitlines() if "did not converge" in line]
    assert len(warning) == 1 and all(name in warning[0] for name in ACTIONS)
    rc, info, _ = _run(capsys, "train", "--info", out_path)
    header = next(line for line in info.splitlines() if line.startswith("action"))
    assert header.split()[-1] == "converged"
    rows = [line.split() for line in info.splitlines() if line.split()[:1] and line.split()[0] in ACTIONS]
    assert [row[-1] for row in rows] == ["NO", "NO"]
    rc, _, err = _run(capsys, "train", *recordings, "--out", out_path, "--force", "--components", 2,
                      "--code-version", "x")
    assert rc == 0 and "did not converge" not in err
    rc, info, _ = _run(capsys, "train", "--info", out_path)
    rows = [line.split() for line in info.splitlines() if line.split()[:1] and line.split()[0] in ACTIONS]
    assert [row[-1] for row in rows] == ["yes", "yes"]


def test_git_provenance_only_from_the_projects_own_checkout(monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess

    import handreplay.common.provenance as train_cmd

    calls: list[list[str]] = []
    toplevel = {"path": str(train_cmd._ROOT)}

    def fake_run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
        calls.append(cmd)
        if "--show-toplevel" in cmd:
            return subprocess.CompletedProcess(cmd, 0, toplevel["path"] + "\n", "")
        if "--verify" in cmd:
            return subprocess.CompletedProcess(cmd, 0, "a" * 40 + "\n", "")
        if cmd[3:] == ["diff", "--quiet", "HEAD", "--"]:
            return subprocess.CompletedProcess(cmd, 1, "", "")
        raise AssertionError(f"unexpected git command {cmd}")

    monkeypatch.setattr(train_cmd.subprocess, "run", fake_run)
    monkeypatch.setattr(train_cmd, "package_version", lambda: "1.0")
    source = train_cmd.source_digest()
    assert train_cmd.code_version(None) == {"handreplay": "1.0", "source_sha256": source, "git_commit": "a" * 40,
                                            "git_dirty": True}
    assert not any("status" in cmd for cmd in calls)  # `git status` may rewrite .git/index
    toplevel["path"] = str(train_cmd._ROOT.parent)  # an unrelated repository around an unpacked copy
    assert train_cmd.code_version(None) == {"handreplay": "1.0", "source_sha256": source}


def test_train_refuses_bad_keypoints(tmp_path: Path, recordings: list[Path], capsys: pytest.CaptureFixture[str],
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from handreplay.formats.recording_io import read_recording

    rec = read_recording(recordings[0])
    rec.keypoints[3, 0] = [np.nan, np.nan, 1.0]
    bad = tmp_path / "bad.mcap"
    write_unvalidated(bad, rec, monkeypatch)
    rc, _, err = _run(capsys, "train", bad, *recordings[1:], "--out", tmp_path / "p.npz")
    assert rc == 2 and f"{bad}: topic /hand/keypoints, frame 3: visible keypoint 0" in err and "Traceback" not in err
    assert not (tmp_path / "p.npz").exists()


def _many_actions(path: Path, n_actions: int, *, executions: int = 3, span: int = 4) -> Path:
    """A recording holding ``executions`` executions of each of ``n_actions`` actions, one after another."""
    T = n_actions * executions * span
    names = [f"a{i:02d}" for i in range(n_actions)]
    found = [Execution(name, s, s + 1, s + span - 1) for i, name in enumerate(names)
             for s in range(i * executions * span, (i + 1) * executions * span, span)]
    labels = [FREE_LABEL] * T
    for e in found:
        labels[e.start:e.end + 1] = [e.action] * (e.end + 1 - e.start)
    base = make_recording(T)
    write_recording(path, dataclasses.replace(base, labels=labels, phase=None,
                                              info=dataclasses.replace(base.info, actions=names, executions=found)))
    return path


def test_more_actions_than_a_priors_file_holds_are_refused_at_train_time(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 23: `replay train` wrote priors of 51 actions that every reader of priors then refused."""
    out = tmp_path / "priors.npz"
    rc, _, err = _run(capsys, "train", _many_actions(tmp_path / "many.mcap", MAX_ACTIONS + 1), "--out", out,
                      "--components", 1, "--frames", 4)
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "many.mcap" in err and f"at most {MAX_ACTIONS}" in err and "51st" in err
    assert not out.exists()


@pytest.mark.slow
def test_as_many_actions_as_a_priors_file_holds_train_and_read_back(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "priors.npz"
    rc, _, err = _run(capsys, "train", _many_actions(tmp_path / "most.mcap", MAX_ACTIONS), "--out", out,
                      "--components", 1, "--frames", 4)
    assert rc == 0, err
    assert len(load_priors(out).actions) == MAX_ACTIONS
