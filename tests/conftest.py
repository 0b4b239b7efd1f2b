"""Fixtures that several test files share (pytest finds them here; plain helpers are in ``support``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from support import fake_make_tracker, load_fuzz


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> None:
    """Runs get ``support.FakeTracker`` instead of a real tracker: fast and deterministic, for the tests
    of what is around a tracker (run files, eval, sweeps), not of a tracker."""
    from handreplay.replay import pipeline  # imported when used, so collecting other tests does not load replay

    monkeypatch.setattr(pipeline, "make_tracker", fake_make_tracker)


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic recording with executions (trainable, trackable): ``benchmarks/fuzz.py``'s."""
    from handreplay.formats.recording_io import write_recording

    path = tmp_path_factory.mktemp("sample") / "sample.mcap"
    write_recording(path, load_fuzz().small_recording(), chunk_size=8192)
    return path


# --- no test leaves a process behind ---------------------------------------------------------------
# Issue 27: a viewer test left `rerun --serve-grpc` running after the suite. The pytest process becomes a
# child subreaper (Linux), so a grandchild whose parent exits (a viewer spawned by a `replay run` subprocess)
# is re-parented to it instead of to init, and the check at the end of the session sees every process a
# test started, however deep, that is still alive.

_PR_SET_CHILD_SUBREAPER = 36
LEFTOVER_GRACE_S = 20.0
"""Seconds processes get to end on their own after the last test (a pool shutting down, a viewer quitting)."""


def _children() -> dict[int, str]:
    """This process's living children (pid -> command line), zombies reaped."""
    import os

    me, found = os.getpid(), {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as f:
                stat = f.read()
            # "pid (comm) state ppid ...": comm may hold spaces and parentheses, so split after the last ')'
            state, ppid = stat[stat.rindex(b")") + 2:].split()[:2]
            if int(ppid) != me:
                continue
            if state == b"Z":
                os.waitpid(int(entry), os.WNOHANG)  # an orphan that ended: ours to reap now
                continue
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                found[int(entry)] = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except (OSError, ValueError, ChildProcessError):
            continue  # ended while we looked, or not ours to wait for
    return found


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind() -> Iterator[None]:
    """Fails the session (an error at the last test's teardown) if a process a test started outlives the
    suite: each is named with its command line, and killed so that it does not outlive the check either."""
    import ctypes
    import os
    import signal
    import sys
    import time

    if not sys.platform.startswith("linux") or not os.path.isdir("/proc"):
        yield
        return
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
    before = set(_children())  # the interpreter's own helpers, if any, are not the tests'
    yield
    deadline = time.monotonic() + LEFTOVER_GRACE_S
    while (left := {p: c for p, c in _children().items() if p not in before}) and time.monotonic() < deadline:
        time.sleep(0.5)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
    assert not left, "tests left processes running: " + "; ".join(f"{p}: {c}" for p, c in sorted(left.items()))
