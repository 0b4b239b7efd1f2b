"""replay.pipeline: a RunSpec runs as `replay run` runs it, and a run reads its recording at most twice."""

from __future__ import annotations

import builtins
import dataclasses
import io
import os
import pickle
from pathlib import Path
from typing import Any

import pytest
from support import DEMO

from handreplay.common.errors import InputError
from handreplay.formats.run_file import read_lineage
from handreplay.replay.cli import main as replay_main
from handreplay.replay.pipeline import RunSpec, execute, prepare, run


class _Counting:
    """A file object that counts the bytes read through it."""

    def __init__(self, f: Any, counter: list[int]) -> None:
        self._f, self._counter = f, counter

    def read(self, *args: Any) -> bytes:
        data = self._f.read(*args)
        self._counter[0] += len(data)
        return data

    def readinto(self, buffer: Any) -> int | None:
        n = self._f.readinto(buffer)
        self._counter[0] += n or 0
        return n

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _Counting:
        return self

    def __exit__(self, *exc: object) -> None:
        self._f.close()

    def __iter__(self) -> Any:
        return iter(self._f)


def _count_reads(monkeypatch: pytest.MonkeyPatch, target: Path) -> list[int]:
    """[bytes read from ``target``] through every file object opened from here on.

    ``open`` and ``io.open`` (which ``os.fdopen`` uses) are wrapped; a file is ``target`` when it is the
    same inode, however it was opened (by path or from a descriptor).
    """
    counter = [0]
    real_open = builtins.open
    wanted = target.stat()

    def counting_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
        f = real_open(file, mode, *args, **kwargs)
        if "r" in mode:
            st = os.fstat(f.fileno())
            if (st.st_dev, st.st_ino) == (wanted.st_dev, wanted.st_ino):
                return _Counting(f, counter)
        return f

    monkeypatch.setattr(builtins, "open", counting_open)
    monkeypatch.setattr(io, "open", counting_open)
    return counter


def test_the_counter_counts(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "x.bin"
    path.write_bytes(b"0123456789" * 100)
    counter = _count_reads(monkeypatch, path)
    with open(path, "rb") as f:
        f.read(10)
    with open(path, "rb", buffering=0) as f:
        f.readinto(bytearray(1000))
    with os.fdopen(os.open(path, os.O_RDONLY), "rb") as f:
        f.read(5)
    with open(tmp_path / "y.bin", "wb") as f:  # another file: not counted
        f.write(b"x")
    assert counter == [1015]


@pytest.mark.slow
def test_a_full_run_reads_the_recording_at_most_twice(tmp_path: Path, fake: None,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # One pass that checks the CRCs and hashes (prepare), one that streams the frames (execute); the chunk
    # holding the calibration is read once for both (measured: 3.40x before either, 1.93x after).
    counter = _count_reads(monkeypatch, DEMO)
    summary = run(RunSpec(DEMO, "pf", out=tmp_path / "r.run.mcap", rerun="none", timings=False))
    size = DEMO.stat().st_size
    assert summary.frames > 0
    assert counter[0] >= size  # the frames were read through the counter: it cannot pass by seeing nothing
    assert counter[0] <= 2 * size, f"read {counter[0] / size:.2f}x the recording's bytes"


def test_a_spec_runs_what_replay_run_runs(tmp_path: Path, fake: None) -> None:
    cli = tmp_path / "cli.run.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm", "--seed", "3", "--occlude", "drop=0.3", "--frames",
                        "2:20", "--no-rrd", "--no-timings", "--out", str(cli)]) == 0
    spec = RunSpec(str(DEMO), "lm", seed=3, occlusion="drop=0.3", frames="2:20", out=str(tmp_path / "api.run.mcap"),
                   rerun="none", timings=False)
    assert isinstance(spec.recording, Path) and isinstance(spec.out, Path)  # strings are taken as paths
    with prepare(spec) as prepared:
        run_id, frame_range = prepared.run_id, prepared.frame_range
    summary = run(spec)
    assert frame_range == (2, 20) and summary.frames == 18
    assert (tmp_path / "api.run.mcap").read_bytes() == cli.read_bytes()
    assert run_id == read_lineage(cli)["run_id"]  # known before running
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.seed = 4  # type: ignore[misc]


def test_runs_dir_names_the_run_by_its_id(tmp_path: Path, fake: None) -> None:
    spec = RunSpec(DEMO, "pf-free", frames="0:6", runs_dir=tmp_path, rerun="none", timings=False)
    prepared = prepare(spec)
    assert prepared.out == tmp_path / f"{prepared.run_id}.mcap" and not prepared.out.exists()
    execute(prepared)
    assert prepared.out.is_file()


@pytest.mark.parametrize(("changes", "message"), [
    ({"particles": 0}, "--particles must be at least 1"),
    ({"seed": -1}, "--seed must be a non-negative integer"),
    ({"tracker": "kalman"}, "unknown tracker"),
    ({"rerun": "tv"}, "rerun must be one of"),
    ({"rerun": "connect"}, "needs the viewer's URL"),
    ({"occlusion": "drop=2"}, "--occlude"),
    ({"frames": "9:3"}, "--frames '9:3' must be A:B"),
    ({"out": Path("x.txt")}, "the run file must end in .mcap"),
])
def test_bad_specs_are_refused_before_any_output(tmp_path: Path, changes: dict[str, Any], message: str) -> None:
    spec = dataclasses.replace(RunSpec(DEMO, "lm-free", out=tmp_path / "r.run.mcap", rerun="none"), **changes)
    with pytest.raises(InputError, match=message.replace(".", r"\.")):
        run(spec)
    assert list(tmp_path.iterdir()) == []


def test_a_spec_names_files_and_travels_to_workers() -> None:
    # Sweeps pickle specs to worker processes and Dask workers: paths, never open handles.
    spec = RunSpec(str(DEMO), "pf", priors="p.npz", frames="0:5")
    assert pickle.loads(pickle.dumps(spec)) == spec and spec.priors == Path("p.npz")
    with pytest.raises(TypeError):
        RunSpec(io.BytesIO(b""))  # type: ignore[arg-type]
