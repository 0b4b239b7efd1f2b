"""Hostile input and faults (issue 14), driven through the CLIs as a user would: one line and exit 2
(or recover's documented codes), never a traceback, a hang, a silent misread, a lost or replaced output.

Crafted files are made here with ``benchmarks/fuzz.py``'s crafting helpers; read-only and full disks
are a read-only bind mount and a small tmpfs, which need root (skipped with the reason otherwise).
"""

from __future__ import annotations

import importlib.util
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
from support import one_line_error, processes_naming, temp_files, wait_for

import handreplay.schemas as S
from handreplay.formats.recording_io import read_recording
from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
_SPEC = importlib.util.spec_from_file_location("handreplay_fuzz", ROOT / "benchmarks" / "fuzz.py")
assert _SPEC is not None and _SPEC.loader is not None
fuzz = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = fuzz
_SPEC.loader.exec_module(fuzz)

PRIORS = ROOT / "recordings" / "priors.npz"


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _commands(path: Path, out: Path) -> list[tuple[object, list[str]]]:
    """Every command that reads a recording, each with fresh outputs in ``out``."""
    return [
        (recorder_main, ["info", str(path)]),
        (replay_main, ["view", str(path), "--out", str(out / "v.rrd")]),
        (replay_main, ["run", str(path), "--tracker", "lm-free", "--no-rrd", "--out", str(out / "r.mcap")]),
        (replay_main, ["train", str(path), "--out", str(out / "p.npz"), "--components", "1"]),
        (replay_main, ["lineage", str(path)]),
    ]


# --- 1. sizes taken on trust ------------------------------------------------------------------


@pytest.mark.parametrize("frames", [10**12, 3 * 10**8])
def test_declared_frame_counts_are_checked_before_allocating(tmp_path: Path, sample: Path, frames: int,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "forged.mcap"
    path.write_bytes(fuzz.declare_messages(sample.read_bytes(), S.TOPIC_KEYPOINTS, frames))
    before = _peak_mb()
    for main, argv in _commands(path, tmp_path)[:4]:
        assert main(argv) == 2, argv
        err = one_line_error(capsys)
        assert f"declare {frames} messages on {S.TOPIC_KEYPOINTS}" in err and str(path) in err
    assert _peak_mb() - before < 200
    assert sorted(p.name for p in tmp_path.iterdir()) == ["forged.mcap"]  # no output, no temporary file


def test_a_chunk_bomb_on_a_topic_we_do_not_read_is_never_decompressed(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bomb.mcap"
    expands = 600 << 20  # above MAX_CHUNK_BYTES: refused before decompression wherever it is read
    fuzz.bomb_recording(path, fuzz.small_recording(), expands_to=expands, declared=expands, content_size=True)
    assert path.stat().st_size < 1 << 20
    before = _peak_mb()
    for main, argv in _commands(path, tmp_path):
        assert main(argv) == 0, argv
    capsys.readouterr()
    # recover copies every chunk: the bomb is one it cannot, and says so; the frames are all kept
    assert replay_main(["recover", str(path), str(tmp_path / "rec.mcap")]) == 3
    out = capsys.readouterr().out
    assert "above the cap" in out and "LOSSY" in out
    assert read_recording(tmp_path / "rec.mcap").n_frames == read_recording(path).n_frames
    assert _peak_mb() - before < 300


def test_a_chunk_that_expands_beyond_its_declared_size_is_cut_there(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bomb.mcap"
    fuzz.bomb_recording(path, fuzz.small_recording(), expands_to=600 << 20, declared=4096, content_size=False)
    before = _peak_mb()
    assert replay_main(["recover", str(path), str(tmp_path / "rec.mcap")]) == 3
    assert "decompresses to more than 4096 bytes" in capsys.readouterr().out
    assert _peak_mb() - before < 100


# --- 2. priors files ----------------------------------------------------------------------------


def test_hostile_priors_files_give_one_line(tmp_path: Path, sample: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = _peak_mb()
    labels = []
    for index, (label, data) in enumerate(fuzz.hostile_priors(PRIORS)):
        path = tmp_path / "hostile.npz"
        path.write_bytes(data)
        calls = [["train", "--info", str(path)], ["lineage", str(path)]]
        if index in (2, 4):  # the huge member and the zip bomb: through `replay run --priors` too
            calls.append(["run", str(sample), "--priors", str(path), "--no-rrd", "--out", str(tmp_path / "r.mcap")])
        for argv in calls:
            assert replay_main(argv) == 2, (label, argv)
            err = one_line_error(capsys)
            assert str(path) in err, (label, err)
        labels.append(label)
    assert len(labels) >= 7 and not (tmp_path / "r.mcap").exists()
    assert _peak_mb() - before < 200  # the 2 GiB zip bomb is refused before a byte of it is inflated


# --- 3. schemas with the right name and other content ----------------------------------------


def test_a_schema_with_our_name_and_other_field_numbers_is_refused(tmp_path: Path, sample: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "swapped.mcap"
    fuzz.rewrite(sample.read_bytes(), path, schema_data=(
        S.TOPIC_CALIBRATION, fuzz.swapped_schema(S.SCHEMA_CAMERA_CALIBRATION, "width", "height")))
    for main, argv in _commands(path, tmp_path)[:4]:
        assert main(argv) == 2, argv
        err = one_line_error(capsys)
        assert f"topic {S.TOPIC_CALIBRATION}: schema {S.SCHEMA_CAMERA_CALIBRATION} is not ours" in err
        assert "CameraCalibration.width as field 3 (fixed32), ours as field 2" in err
    # the same file with our schema, rewritten by another writer, reads as before
    same = tmp_path / "same.mcap"
    fuzz.rewrite(sample.read_bytes(), same)
    assert read_recording(same).camera == read_recording(sample).camera


# --- 4. dataset paths escaping the root --------------------------------------------------------


def _forge_head(root: Path, entries: list[object]) -> None:
    """Point HEAD at a new version whose manifest holds ``entries``, every id consistent with its content."""
    import hashlib
    import json

    from handreplay.recorder.dataset import manifest_text

    store = root / ".handreplay"
    text = manifest_text(entries)  # type: ignore[arg-type]
    manifest_sha = hashlib.sha256(text.encode()).hexdigest()
    (store / "manifests" / f"{manifest_sha}.tsv").write_text(text)
    record = {"format": "handreplay.dataset.version", "format_version": 1,
              "parent": (store / "HEAD").read_text().strip(), "message": "forged", "time": "2026-01-01T00:00:00Z",
              "manifest": manifest_sha, "files": len(entries), "bytes": 1}
    data = (json.dumps(record, indent=2, sort_keys=True, ensure_ascii=False) + "\n").encode()
    version = hashlib.sha256(data).hexdigest()
    (store / "versions" / f"{version}.json").write_bytes(data)
    (store / "HEAD").write_text(version + "\n")


@pytest.fixture()
def dataset_root(tmp_path: Path, sample: Path, capsys: pytest.CaptureFixture[str]) -> Path:
    root = tmp_path / "data"
    root.mkdir()
    (root / "a.mcap").write_bytes(sample.read_bytes())
    assert recorder_main(["dataset", "commit", "--root", str(root), "-m", "first"]) == 0
    capsys.readouterr()
    return root


@pytest.mark.parametrize("forged", ["../outside/x.mcap", "../../../../../etc/hostname", "/etc/passwd", "sub/../../x.mcap",
                                    "./a.mcap"])
def test_a_manifest_naming_paths_outside_the_root_is_refused(tmp_path: Path, dataset_root: Path, forged: str,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    from handreplay.recorder.dataset import Dataset

    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "x.mcap").write_bytes(b"outside the dataset")
    entry = next(iter(Dataset(dataset_root).manifest(Dataset(dataset_root).head()).values()))
    _forge_head(dataset_root, [entry, dataclasses.replace(entry, path=forged)])
    for argv in (["verify"], ["status"], ["log"], ["diff", "HEAD~1", "HEAD"]):
        assert recorder_main(["dataset", *argv, "--root", str(dataset_root)]) == 2, argv
        err = one_line_error(capsys)
        assert "corrupt dataset store" in err and "outside the dataset" in err, err


def test_a_manifest_path_through_a_linked_folder_is_refused(tmp_path: Path, dataset_root: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    from handreplay.recorder.dataset import Dataset

    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "a.mcap").write_bytes((dataset_root / "a.mcap").read_bytes())
    (dataset_root / "link").symlink_to(tmp_path / "elsewhere", target_is_directory=True)
    entry = next(iter(Dataset(dataset_root).manifest(Dataset(dataset_root).head()).values()))
    _forge_head(dataset_root, [dataclasses.replace(entry, path="link/a.mcap")])
    assert recorder_main(["dataset", "verify", "--root", str(dataset_root)]) == 2
    assert "a folder that is a link out of it" in one_line_error(capsys)


# --- 5. inputs that are not regular files --------------------------------------------------------


class _Hang(BaseException):
    pass


def _within(seconds: float, call: object, *args: object) -> object:
    import signal

    def alarm(signum: int, frame: object) -> None:
        raise _Hang(f"still running after {seconds} s")

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return call(*args)  # type: ignore[operator]
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_a_fifo_is_refused_at_once_by_every_reader(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    out.mkdir()
    calls = [
        (recorder_main, ["info", str(fifo)]),
        (recorder_main, ["info", "--recover", str(fifo)]),
        (replay_main, ["view", str(fifo), "--out", str(out / "v.rrd")]),
        (replay_main, ["run", str(fifo), "--no-rrd", "--out", str(out / "r.mcap")]),
        (replay_main, ["recover", str(fifo), str(out / "rec.mcap")]),
        (replay_main, ["train", str(fifo), "--out", str(out / "p.npz")]),
        (replay_main, ["train", "--info", str(fifo)]),
        (replay_main, ["lineage", str(fifo)]),
        (replay_main, ["run", str(ROOT / "recordings" / "demo.mcap"), "--priors", str(fifo), "--no-rrd",
                       "--out", str(out / "r.mcap")]),
    ]
    for main, argv in calls:
        assert _within(10, main, argv) == 2, argv
        err = one_line_error(capsys)
        assert f"{fifo}: is a FIFO (named pipe), expected a regular" in err, err
    assert list(out.iterdir()) == []  # no output, no temporary file
    assert _within(10, recorder_main, ["info", "/dev/zero"]) == 2
    assert "is a device" in one_line_error(capsys)


# --- 6. read-only and full disks -----------------------------------------------------------------


def _mount(*args: str) -> None:
    result = subprocess.run(["mount", *args], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        pytest.skip(f"cannot mount ({result.stderr.strip() or 'mount failed'}): needs root and CAP_SYS_ADMIN")


@pytest.fixture()
def read_only(tmp_path: Path, sample: Path) -> object:
    """A folder holding a copy of the sample recording (and a dataset of it), mounted read-only."""
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root")
    source = tmp_path / "source"
    source.mkdir()
    (source / "a.mcap").write_bytes(sample.read_bytes())
    assert recorder_main(["dataset", "commit", "--root", str(source), "-m", "first"]) == 0
    (source / "b.mcap").write_bytes(sample.read_bytes())  # something for a commit to record
    target = tmp_path / "ro"
    target.mkdir()
    _mount("--bind", str(source), str(target))
    try:
        result = subprocess.run(["mount", "-o", "remount,bind,ro", str(target)], capture_output=True, check=False)
        if result.returncode != 0:
            pytest.skip("cannot remount read-only")
        yield target
    finally:
        subprocess.run(["umount", str(target)], check=False)


def test_a_read_only_disk_is_one_line_naming_the_output(tmp_path: Path, read_only: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    rec = read_only / "a.mcap"
    run = tmp_path / "run.mcap"
    assert replay_main(["run", str(rec), "--tracker", "lm-free", "--no-rrd", "--out", str(run), "--no-timings"]) == 0
    calls = [
        (replay_main, ["run", str(rec), "--tracker", "lm-free", "--out", str(read_only / "r.mcap")], "r.mcap"),
        (replay_main, ["view", str(rec), "--out", str(read_only / "a.rrd")], "a.rrd"),
        (recorder_main, ["synth", "--out", str(read_only / "s.mcap"), "--executions", "1"], "s.mcap"),
        (replay_main, ["recover", str(rec), str(read_only / "rec.mcap")], "rec.mcap"),
        (replay_main, ["train", str(rec), "--out", str(read_only / "p.npz"), "--components", "1"], "p.npz"),
        (replay_main, ["eval", str(run), "--out", str(read_only / "eval")], "eval"),
        (recorder_main, ["dataset", "commit", "--root", str(read_only), "-m", "again", "--jobs", "1"], ".handreplay"),
        (recorder_main, ["dataset", "tag", "--root", str(read_only), "v1"], "v1"),
    ]
    capsys.readouterr()
    for main, argv, name in calls:
        assert main(argv) == 2, argv
        err = one_line_error(capsys)
        assert "read-only file system" in err and name in err, (argv, err)
    # status only reads: it still works (its cache is just not updated)
    assert recorder_main(["dataset", "status", "--root", str(read_only)]) == 0


@pytest.fixture()
def full_disk(tmp_path: Path) -> object:
    """A 256 KiB tmpfs: room for a small output, not for a run's Rerun file."""
    if os.geteuid() != 0:
        pytest.skip("a tmpfs mount needs root")
    target = tmp_path / "full"
    target.mkdir()
    _mount("-t", "tmpfs", "-o", "size=256k", "tmpfs", str(target))
    try:
        yield target
    finally:
        subprocess.run(["umount", str(target)], check=False)


def _console(*argv: str, timeout: float = 120) -> tuple[int, str]:
    """A command as the console script runs it (its own process: Rerun's runtime is never shared)."""
    proc = _cli(*argv)
    rc = proc.wait(timeout=timeout)
    return rc, proc.stderr.read()  # type: ignore[union-attr]


@pytest.mark.slow
def test_a_full_disk_never_leaves_a_cut_output_reported_as_written(tmp_path: Path, sample: Path,
                                                                    full_disk: Path) -> None:
    run, rrd = tmp_path / "r.mcap", full_disk / "r.rrd"
    # the run file fits elsewhere; the Rerun file (about 1 MB) does not fit: its sink fails silently
    rc, err = _console("run", str(sample), "--out", str(run), "--rrd", str(rrd), "--particles", "50")
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert str(rrd) in err and "did not finish the .rrd file" in err and "disk full" in err, err
    assert not run.exists() and list(full_disk.iterdir()) == []  # all or nothing; temporary files gone
    calls = [
        ["run", str(sample), "--particles", "50", "--no-rrd", "--out", str(full_disk / "r.mcap")],
        ["recover", str(sample), str(full_disk / "big.mcap")],
    ]
    (full_disk / "filler").write_bytes(bytes(150 << 10))  # leave ~100 KiB: the view's .rrd (~250 KB) cannot fit
    calls.append(["view", str(sample), "--out", str(full_disk / "v.rrd")])
    for argv in calls:
        rc, err = _console(*argv)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (argv, err)
        assert "disk full" in err and str(full_disk) in err, (argv, err)
        assert sorted(p.name for p in full_disk.iterdir()) == ["filler"], argv


@pytest.mark.slow
def test_a_run_whose_rerun_blueprint_fills_the_disk_ends_in_one_line_not_a_hang(sample: Path,
                                                                                  full_disk: Path) -> None:
    # Issue 23's fuzzer: `replay run` onto a 42 KiB tmpfs hung in one try of two, past SIGTERM, inside Rerun's
    # set_sinks (its ~94 kB blueprint filled the disk and the sink's writer thread stopped). Room for less
    # than the blueprint, several tries: each must end within the limit, one line, nothing left.
    (full_disk / "filler").write_bytes(bytes(212 << 10))
    for attempt in range(3):
        rc, err = _console("run", str(sample), "--particles", "50", "--out", str(full_disk / "r.mcap"), timeout=90)
        assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (attempt, err)
        assert "disk full" in err, (attempt, err)
        assert sorted(p.name for p in full_disk.iterdir()) == ["filler"], attempt


@pytest.mark.slow
def test_viewing_a_run_onto_a_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path, sample: Path,
                                                                      full_disk: Path) -> None:
    # Issue 23: `replay view RUN.mcap` flushed its Rerun stream without a limit: a file sink stopped by a
    # full disk gave "RuntimeError: File-writer thread shut down prematurely" and a traceback.
    run = tmp_path / "r.mcap"
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--no-rrd", "--out", str(run),
                        "--no-timings"]) == 0
    (full_disk / "filler").write_bytes(bytes(200 << 10))  # leave ~56 KiB: the run's .rrd cannot fit
    rc, err = _console("view", str(run), "--out", str(full_disk / "v.rrd"))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "disk full" in err and str(full_disk / "v.rrd") in err, err
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler"]


# --- 7. outputs replaced without --force ---------------------------------------------------------


def test_a_file_that_appears_during_a_run_is_never_replaced(tmp_path: Path, sample: Path,
                                                             monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from handreplay.replay import pipeline

    out = tmp_path / "r.mcap"
    real = pipeline.replay_frames

    def meanwhile(*args: object, **kwargs: object) -> object:
        out.write_bytes(b"another run's output")  # e.g. a second `replay run --out r.mcap` finished first
        return real(*args, **kwargs)

    monkeypatch.setattr(pipeline, "replay_frames", meanwhile)
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--frames", "0:20", "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert "appeared at the output path while this command ran" in err and str(out) in err
    assert out.read_bytes() == b"another run's output"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]  # no .rrd, no temporary file
    # with --force it is replaced, as asked
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--frames", "0:20", "--out", str(out),
                        "--force"]) == 0
    assert out.read_bytes() != b"another run's output"


@pytest.mark.slow
def test_two_runs_with_one_output_one_wins_one_says_so(tmp_path: Path, sample: Path) -> None:
    out = tmp_path / "r.mcap"
    argv = [sys.executable, "-m", "handreplay.replay.cli", "run", str(sample), "--tracker", "lm-free",
            "--frames", "0:60", "--no-rrd", "--out", str(out), "--no-timings"]
    procs = [subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=120), p.stderr.read()) for p in procs]  # type: ignore[union-attr]
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    loser = next(err for rc, err in results if rc == 2)
    assert "output exists already" in loser or "appeared at the output path" in loser
    assert read_recording  # the winner's file is a complete run
    from handreplay.formats.run_file import read_run

    assert len(read_run(out).frames) == 60
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.mcap"]


# --- 8. signals ----------------------------------------------------------------------------------


def _cli(*argv: str, cwd: Path | None = None) -> subprocess.Popen[str]:
    module = "handreplay.replay.cli" if argv[0] != "recorder" else "handreplay.recorder.cli"
    args = argv if argv[0] != "recorder" else argv[1:]
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=cwd)


def _catches(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler of its own for ``signum`` (Linux: SigCgt in /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signum - 1) & 1)
    return False


@pytest.mark.parametrize("signum, code", [(2, 130), (15, 143)])
def test_sigint_and_sigterm_during_the_imports_are_one_line(tmp_path: Path, sample: Path, signum: int,
                                                            code: int) -> None:
    proc = _cli("run", str(sample), "--out", str(tmp_path / "r.mcap"))
    # Once the CLI catches SIGTERM its handlers are in (common.signals.install, before the command modules
    # load): a fixed sleep sent the signal before that on a loaded machine (issue 27), a Python traceback.
    wait_for(lambda: _catches(proc.pid, 15))
    proc.send_signal(signum)
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert rc == code and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1 and "interrupted (SIG" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.parametrize("signum, code", [(15, 143), (2, 130)])
def test_a_signal_mid_run_removes_every_temporary_file(tmp_path: Path, sample: Path, signum: int, code: int) -> None:
    proc = _cli("run", str(sample), "--particles", "100", "--out", str(tmp_path / "r.mcap"))
    wait_for(lambda: len(temp_files(tmp_path)) == 2)  # the run file's and the .rrd's, being written
    proc.send_signal(signum)
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert rc == code and "Traceback" not in err and f"interrupted ({'SIGTERM' if signum == 15 else 'SIGINT'})" in err
    assert list(tmp_path.iterdir()) == []  # no output, no temporary file


@pytest.mark.slow
def test_recorder_synth_interrupted_says_so(tmp_path: Path) -> None:
    out = tmp_path / "synth"
    proc = _cli("recorder", "synth", "--out", str(out), "--subjects", "8", "--executions-per-action", "3")
    wait_for(lambda: out.is_dir() and any(out.iterdir()))  # the first of eight files is being written
    proc.send_signal(2)
    rc = proc.wait(timeout=60)
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert rc == 130 and "interrupted (SIGINT)" in err and "Traceback" not in err, err
    assert temp_files(tmp_path) == []
    assert len(list(out.iterdir())) < 8


def test_temporary_files_of_killed_commands_are_named_and_cleaned(tmp_path: Path, dataset_root: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    proc = _cli("run", str(dataset_root / "a.mcap"), "--particles", "100", "--out", str(dataset_root / "r.mcap"))
    wait_for(lambda: len(temp_files(dataset_root)) == 2)
    proc.kill()  # SIGKILL: no cleanup is possible
    proc.wait(timeout=30)
    left = temp_files(dataset_root)
    assert len(left) == 2
    assert recorder_main(["dataset", "status", "--root", str(dataset_root)]) == 0
    out = capsys.readouterr().out
    for name in left:
        assert f"temporary file of an interrupted command (pid {proc.pid}, no longer running): {name}" in out
    assert "`recorder dataset clean`" in out
    assert recorder_main(["dataset", "clean", "--root", str(dataset_root), "--dry-run"]) == 0
    assert temp_files(dataset_root) == left
    assert recorder_main(["dataset", "clean", "--root", str(dataset_root)]) == 0
    assert temp_files(dataset_root) == [] and "removed: .r.mcap" in capsys.readouterr().out


def test_a_commit_killed_before_head_moved_is_reported_and_restored(dataset_root: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from handreplay.recorder.dataset import Dataset, Entry, manifest_text

    # what a SIGKILL between writing manifest.tsv and moving HEAD leaves
    manifest = dataset_root / ".handreplay" / "manifest.tsv"
    good = manifest.read_text()
    entry = Entry("new.mcap", "0" * 64, 1, 1, "s", "x", 1)
    manifest.write_text(manifest_text([*Dataset(dataset_root).manifest(Dataset(dataset_root).head()).values(), entry]))
    assert recorder_main(["dataset", "status", "--root", str(dataset_root)]) == 0
    assert "manifest.tsv does not match HEAD (a commit was interrupted" in capsys.readouterr().out
    assert recorder_main(["dataset", "verify", "--root", str(dataset_root)]) == 1
    assert "FAILED: store: .handreplay/manifest.tsv does not match HEAD" in capsys.readouterr().out
    assert recorder_main(["dataset", "clean", "--root", str(dataset_root)]) == 0
    assert manifest.read_text() == good
    assert recorder_main(["dataset", "verify", "--root", str(dataset_root)]) == 0


# --- 9. viewer connections -----------------------------------------------------------------------


def _silent_listener(*, answer_probe: bool) -> tuple[object, int]:
    """A TCP server that accepts and then never speaks (or only answers the HTTP/2 probe, then stalls)."""
    import socket
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    held: list[object] = []

    def serve() -> None:
        while True:
            try:
                conn, _ = server.accept()
            except OSError:
                return
            held.append(conn)
            if answer_probe:
                conn.sendall(b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")  # an empty SETTINGS frame, then silence

    threading.Thread(target=serve, daemon=True).start()
    return server, server.getsockname()[1]


@pytest.mark.slow
@pytest.mark.parametrize("case", ["nothing listens", "silent listener", "stalls after the probe", "spawn, no display"])
def test_a_viewer_that_never_answers_costs_time_not_the_run_file(tmp_path: Path, sample: Path, case: str) -> None:

    out = tmp_path / "r.mcap"
    server = None
    env = dict(os.environ)
    if case == "spawn, no display":
        view = ["--spawn"]
        for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
            env.pop(name, None)
    else:
        if case == "nothing listens":
            import socket

            probe = socket.socket()
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
            probe.close()
        else:
            server, port = _silent_listener(answer_probe=case == "stalls after the probe")
        view = ["--connect", f"rerun+http://127.0.0.1:{port}/proxy"]
    # The bound is a hang guard, not a speed test: the run waits at most VIEWER_TIMEOUT_S for the viewer,
    # and a loaded machine may take minutes for the rest (issue 27: 80 s at load 10).
    result = subprocess.run([sys.executable, "-m", "handreplay.replay.cli", "run", str(sample), "--tracker", "lm-free",
                             "--frames", "0:30", "--out", str(out), *view], capture_output=True, text=True,
                            timeout=600, env=env)
    if server is not None:
        server.close()  # type: ignore[attr-defined]
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    assert "warning:" in result.stderr and "the run file" in result.stderr
    from handreplay.formats.run_file import read_run

    assert len(read_run(out).frames) == 30


@pytest.mark.slow
def test_a_real_viewer_server_receives_the_run(tmp_path: Path, sample: Path) -> None:
    import shutil
    import socket

    rerun = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(rerun).exists():
        pytest.skip("the rerun CLI is not installed")
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    # Its own session: the `rerun` console script runs the viewer binary as a child, which a terminate of the
    # script alone left running after the suite (issue 27); the whole group is ended below.
    server = subprocess.Popen([rerun, "--serve-grpc", "--port", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        from handreplay.replay.rerun_recording import viewer_problem

        wait_for(lambda: viewer_problem(f"rerun+http://127.0.0.1:{port}/proxy", 1.0) is None, 30)
        result = subprocess.run([sys.executable, "-m", "handreplay.replay.cli", "run", str(sample), "--tracker",
                                 "lm-free", "--frames", "0:30", "--out", str(tmp_path / "r.mcap"), "--connect",
                                 f"rerun+http://127.0.0.1:{port}/proxy"], capture_output=True, text=True, timeout=600)
        assert result.returncode == 0 and "warning" not in result.stderr, result.stderr
    finally:
        import signal

        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


# --- 10. smaller ---------------------------------------------------------------------------------


def test_recover_of_a_complete_file_whose_frames_do_not_decode_is_lossy(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    import dataclasses

    rec = fuzz.small_recording()
    keypoints = rec.keypoints.copy()
    keypoints[100, :, 2] = 7.0  # confidences outside [0, 1]: frame 100 does not decode
    path = tmp_path / "bad.mcap"
    fuzz._unvalidated(path, dataclasses.replace(rec, keypoints=keypoints))
    assert replay_main(["recover", str(path), str(tmp_path / "out.mcap")]) == 3
    out = capsys.readouterr().out
    assert "LOSSY" in out and "the frames do not all decode" in out
    assert read_recording(tmp_path / "out.mcap").n_frames == 100


def test_recover_of_a_file_cut_before_its_first_chunk_ends_salvages_nothing(tmp_path: Path, sample: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    from handreplay.common.mcap_file import McapFile

    with McapFile(sample) as mcap:
        first = min(mcap.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    path = tmp_path / "cut.mcap"
    path.write_bytes(sample.read_bytes()[: first.chunk_start_offset + first.chunk_length - 1])
    assert replay_main(["recover", str(path), str(tmp_path / "out.mcap")]) == 1
    assert "nothing salvageable" in one_line_error(capsys)
    assert not (tmp_path / "out.mcap").exists() and temp_files(tmp_path) == []


def test_an_error_about_a_huge_value_is_still_one_short_line(tmp_path: Path, sample: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    import numpy as np

    from handreplay.common.errors import MAX_MESSAGE_CHARS
    from handreplay.formats.recording_io import RecordingReader
    from handreplay.schemas.arrays import encode_array
    from handreplay.schemas.v1 import handreplay_pb2 as pb

    with RecordingReader(sample) as reader:
        arrays = reader.shape.to_arrays()
    message = pb.HandShape()
    for name in sorted(arrays):
        encode_array(np.asarray(arrays[name]), out=message.arrays.add(name=name).array)
    for i in range(200_000):  # a shape with 200k arrays it does not know
        encode_array(np.zeros(1), out=message.arrays.add(name=f"extra{i}").array)
    path = tmp_path / "shape.mcap"
    fuzz.rewrite(sample.read_bytes(), path, message_data=(S.TOPIC_SHAPE, message.SerializeToString()))
    assert recorder_main(["info", str(path)]) == 2
    err = one_line_error(capsys)
    assert len(err) <= MAX_MESSAGE_CHARS + len(f"recorder: error: {path}: ") and "more characters" in err, err


def test_sigterm_to_a_sweep_stops_its_workers_and_their_temporary_files(tmp_path: Path, sample: Path) -> None:

    out = tmp_path / "sweep"
    proc = _cli("sweep", str(sample), "--out", str(out), "--trackers", "pf-free", "--seeds", "0,1,2,3,4,5",
                "--particles", "300", "--jobs", "2")
    # Generous: on a loaded machine the workers' start (imports, a cold kernel cache) takes minutes.
    wait_for(lambda: (out / "runs").is_dir() and len(temp_files(out)) >= 1, 600)  # runs in flight in the workers
    proc.send_signal(15)  # the parent only, as `kill PID` does (Ctrl-C would reach the whole group)
    rc = proc.wait(timeout=600)
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert rc == 143 and "interrupted (SIGTERM)" in err and "Traceback" not in err, err
    # It stopped instead of working through the queue (six runs, two at a time): a count, not a clock.
    assert len(list((out / "runs").glob("*.mcap"))) < 6
    wait_for(lambda: temp_files(out) == [], 60)  # the workers unwound too
    wait_for(lambda: not processes_naming(out), 60)  # and are gone: none is left waiting on a lock


