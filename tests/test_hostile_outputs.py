"""Issue 23, classes 2 and 6: the output-path policy of ``common/atomic.py`` (``check_output``),
driven through every writer's CLI. An output is a regular file or absent: a character device,
FIFO, socket, directory, or a link to one, is refused whatever ``--force`` says, and names too
long for the file system (the temporary name included) are refused before anything is computed.
"""

from __future__ import annotations

import os
import socket
import stat
from pathlib import Path

import pytest
from support import one_line_error

from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]
PRIORS = ROOT / "recordings" / "priors.npz"


@pytest.fixture(scope="module")
def run_file(tmp_path_factory: pytest.TempPathFactory, sample: Path) -> Path:
    out = tmp_path_factory.mktemp("run") / "a.run.mcap"
    assert replay_main(["run", str(sample), "--tracker", "lm-free", "--no-rrd", "--out", str(out)]) == 0
    return out


def _writers(sample: Path, run_file: Path, out: Path) -> list[tuple[object, list[str]]]:
    """Each writer with ``out`` as its output (``out`` gets the suffix the writer wants)."""
    return [
        (replay_main, ["run", str(sample), "--tracker", "lm-free", "--no-rrd", "--out", str(out), "--force"]),
        (replay_main, ["run", str(sample), "--tracker", "lm-free", "--out", str(out.parent / "x.run.mcap"),
                       "--rrd", str(out.with_suffix(".rrd")), "--force"]),
        (replay_main, ["view", str(sample), "--out", str(out.with_suffix(".rrd")), "--force"]),
        (replay_main, ["view", str(run_file), "--out", str(out.with_suffix(".rrd")), "--force"]),
        (replay_main, ["train", str(sample), "--out", str(out.with_suffix(".npz")), "--components", "1", "--force"]),
        (replay_main, ["train-shape", str(sample), "--out", str(out.with_suffix(".npz")), "--force"]),
        (replay_main, ["diff", str(run_file), str(run_file), "--png", str(out.with_suffix(".png")), "--force"]),
        (replay_main, ["diff", str(run_file), str(run_file), "--rrd", str(out.with_suffix(".rrd")), "--force"]),
        (replay_main, ["recover", str(sample), str(out), "--force"]),
        (recorder_main, ["synth", "--out", str(out.parent / "synth-s00.mcap"), "--subjects", "1",
                         "--executions-per-action", "1", "--force"]),
    ]


def _make(kind: str, path: Path) -> None:
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "socket":
        server = socket.socket(socket.AF_UNIX)
        server.bind(str(path))
        server.close()
    elif kind == "device":
        try:
            os.mknod(path, 0o644 | stat.S_IFCHR, os.makedev(1, 3))  # what /dev/null is
        except PermissionError:
            pytest.skip("making a character device needs root")
    elif kind == "directory":
        path.mkdir()
    elif kind == "link to a device":
        os.symlink("/dev/null", path)


KINDS = ["fifo", "socket", "device", "directory", "link to a device"]


@pytest.mark.parametrize("kind", KINDS)
def test_force_never_replaces_what_is_not_a_regular_file(tmp_path: Path, sample: Path, run_file: Path, kind: str,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    count = len(_writers(sample, run_file, tmp_path / "o.mcap"))
    for i in range(count):
        folder = tmp_path / str(i)
        folder.mkdir()
        main, argv = _writers(sample, run_file, folder / "o.mcap")[i]
        target = Path(argv[argv.index("--out") + 1] if "--out" in argv else
                      argv[argv.index("--rrd") + 1] if "--rrd" in argv else
                      argv[argv.index("--png") + 1] if "--png" in argv else argv[argv.index("--force") - 1])
        if argv[0] == "recover":
            target = Path(argv[2])
        if argv[0] == "run" and "--rrd" in argv:
            target = Path(argv[argv.index("--rrd") + 1])
        _make(kind, target)
        before = os.lstat(target)
        assert main(argv) == 2, argv
        err = one_line_error(capsys)
        assert str(target) in err and ("not a regular file" in err or "is a directory" in err), (argv, err)
        after = os.lstat(target)
        assert (after.st_mode, after.st_ino) == (before.st_mode, before.st_ino), argv
        assert sorted(p.name for p in folder.iterdir()) == [target.name], argv  # nothing else written
    assert os.path.exists("/dev/null") and stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_a_link_to_a_regular_file_is_an_output_and_force_replaces_the_link(tmp_path: Path, sample: Path) -> None:
    kept = tmp_path / "kept.rrd"
    kept.write_bytes(b"precious")
    link = tmp_path / "v.rrd"
    link.symlink_to(kept)
    assert replay_main(["view", str(sample), "--out", str(link), "--force"]) == 0
    assert kept.read_bytes() == b"precious" and not link.is_symlink() and link.stat().st_size > 0


def test_eval_and_sweep_outputs_follow_the_policy(tmp_path: Path, run_file: Path, sample: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval"
    assert replay_main(["eval", str(run_file), "--recordings", str(sample.parent), "--out", str(out)]) == 0
    capsys.readouterr()
    written = sorted(p for p in out.rglob("*") if p.is_file())
    assert written
    victim = written[0]
    victim.unlink()
    os.mkfifo(victim)
    assert replay_main(["eval", str(run_file), "--recordings", str(sample.parent), "--out", str(out)]) == 2
    err = one_line_error(capsys)
    assert str(victim) in err and "FIFO" in err
    assert stat.S_ISFIFO(os.lstat(victim).st_mode)


@pytest.mark.parametrize("length, what", [(300, "name is too long"), (246, "name is too long")])
def test_names_too_long_for_the_file_system_are_refused_before_any_work(tmp_path: Path, sample: Path, length: int,
                                                                        what: str,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    # 246 characters are a legal name, but its temporary name (.NAME.PID.HEX.tmp) is not
    name = "r" * (length - len(".rrd")) + ".rrd"
    for argv in (["view", str(sample), "--out", str(tmp_path / name)],
                 ["run", str(sample), "--tracker", "lm-free", "--out", str(tmp_path / "r.mcap"),
                  "--rrd", str(tmp_path / name)],
                 ["run", str(sample), "--tracker", "lm-free", "--no-rrd",
                  "--out", str(tmp_path / (name[:-4] + ".mcap"))]):
        assert replay_main(argv) == 2, argv
        err = one_line_error(capsys)
        assert what in err and "at most" in err, err
        assert list(tmp_path.iterdir()) == []


def test_a_path_too_long_for_the_file_system_is_refused(tmp_path: Path, sample: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    limit = os.pathconf(tmp_path, "PC_PATH_MAX")
    deep = tmp_path.joinpath(*(["d" * 200] * (limit // 200 + 1)))
    assert replay_main(["view", str(sample), "--out", str(deep / "v.rrd")]) == 2
    err = one_line_error(capsys)
    assert "path is too long" in err, err
