"""Issue 23, class 9: signals with worker pools (``replay sweep --jobs 2``, ``recorder import joints
--jobs 2``). Ctrl-C reaches the whole process group, ``kill`` the parent only: either way the
parent stops its workers, which remove their own temporary files, and waits for them; no worker
traceback, no temporary file left, no hang. (tests/test_hostile.py has the SIGTERM-to-the-parent
sweep; these add SIGINT to the group and the importer's pool.)
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from support import make_archive, processes_naming, right_and_left, temp_files, wait_for


def _start(module: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env={**os.environ, "HANDREPLAY_PROGRESS_S": "0"})


def _signal(proc: subprocess.Popen[str], signum: int, group: bool) -> None:
    if group:
        os.killpg(proc.pid, signum)  # as Ctrl-C does: the parent and its workers
    else:
        proc.send_signal(signum)


def _finish(proc: subprocess.Popen[str], code: int) -> str:
    rc = proc.wait(timeout=90)
    err = proc.stderr.read()  # type: ignore[union-attr]
    assert rc == code, err
    assert "Traceback" not in err, err
    return err


@pytest.mark.parametrize("signum, group", [(signal.SIGINT, True), (signal.SIGINT, False), (signal.SIGTERM, True)])
def test_a_signal_to_a_sweep_with_workers_leaves_no_temporary_file(tmp_path: Path, sample: Path, signum: int,
                                                                   group: bool) -> None:
    out = tmp_path / "sweep"
    proc = _start("handreplay.replay.cli", "sweep", str(sample), "--out", str(out), "--trackers", "pf-free",
                  "--seeds", "0,1,2,3,4,5,6,7", "--particles", "300", "--jobs", "2")
    wait_for(lambda: (out / "runs").is_dir() and len(temp_files(out)) >= 1, 300)  # runs in flight in the workers
    _signal(proc, signum, group)
    err = _finish(proc, 128 + signum)
    assert f"interrupted ({signal.Signals(signum).name})" in err, err
    assert temp_files(out) == []  # at once: the parent waited for its workers
    wait_for(lambda: not processes_naming(out), 60)


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    right, left = right_and_left(400)
    hands = [(right, "right"), (left, "left")] * 6
    return make_archive(tmp_path_factory.mktemp("archive"), [
        {"joints": hand + 0.001 * np.random.default_rng(i).standard_normal(hand.shape), "subject": f"s{i}",
         "side": side, "object": f"o{i}"} for i, (hand, side) in enumerate(hands)])


@pytest.mark.parametrize("signum, group", [(signal.SIGTERM, False), (signal.SIGINT, True)])
def test_a_signal_to_a_parallel_import_leaves_no_temporary_file(tmp_path: Path, archive: Path, signum: int,
                                                                group: bool) -> None:
    out = tmp_path / "out"
    proc = _start("handreplay.recorder.cli", "import", "joints", str(archive), "--out", str(out), "--jobs", "2")
    wait_for(lambda: out.is_dir() and len(temp_files(out)) >= 1, 300)  # a worker is writing its file
    _signal(proc, signum, group)
    err = _finish(proc, 128 + signum)
    assert f"interrupted ({signal.Signals(signum).name})" in err, err
    assert temp_files(out) == []
    wait_for(lambda: not processes_naming(archive), 60)
