"""Fixtures that several test files share (pytest finds them here; plain helpers are in ``support``)."""

from __future__ import annotations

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
