"""Sweeps on a Dask scheduler (``replay sweep --scheduler``): the same run files, byte for byte, as the local
process pool, and resumable by run id across both executors.

Runs on an in-process ``distributed.LocalCluster`` (threads, no network beyond the process); the ``test``
extra installs distributed, so CI runs it.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import one_line_error

from handreplay.replay.cli import main as replay_main
from handreplay.replay.pipeline import BUNDLED_DEMO
from handreplay.replay.sweep import grid, sweep

distributed = pytest.importorskip("distributed", reason="needs the cluster extra (pip install '.[cluster]')")


def _jobs() -> list:
    # 16 real runs: 2 trackers x 2 occlusion specs x 4 seeds, short so the test stays within seconds.
    return grid([BUNDLED_DEMO], ["lm-free", "pf-free"], ["none", "drop=0.4,burst=3"], [0, 1, 2, 3], particles=64,
                frames="0:8")


@pytest.fixture(scope="module")
def local_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list]:
    # Before any cluster exists in this process: the pool forks, and forking beside Dask's threads is unsafe.
    runs = tmp_path_factory.mktemp("local") / "runs"
    return runs, sweep(_jobs(), runs, workers=2, timings=False)


@pytest.fixture(scope="module")
def cluster(local_runs: tuple[Path, list]):
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                                  silence_logs=50) as c:
        yield c


@pytest.mark.slow
def test_sixteen_runs_on_a_local_cluster_equal_the_process_pool_byte_for_byte(
        local_runs: tuple[Path, list], cluster, tmp_path: Path) -> None:
    local_dir, local = local_runs
    remote = sweep(_jobs(), tmp_path / "runs", scheduler=cluster.scheduler_address, timings=False)
    assert len(local) == len(remote) == 16
    assert all(r.ran and r.metrics is not None for r in local + remote)
    assert [r.job for r in remote] == [r.job for r in local] == _jobs()  # grid order, whatever finished first
    for a, b in zip(local, remote, strict=True):
        assert a.path.name == b.path.name
        assert a.path.read_bytes() == b.path.read_bytes(), a.path.name
        assert a.metrics.values.keys() == b.metrics.values.keys()
        assert all(a.metrics.values[k] == b.metrics.values[k] or a.metrics.counts[k] == 0 for k in a.metrics.values)
    assert len({r.path.name for r in local}) == 16  # 16 distinct run ids


@pytest.mark.slow
def test_a_sweep_resumes_across_executors(local_runs: tuple[Path, list], cluster, tmp_path: Path) -> None:
    _, local = local_runs
    jobs = _jobs()
    runs = tmp_path / "runs"
    first = sweep(jobs[::2], runs, workers=1, timings=False)  # half here, in this process
    both = sweep(jobs, runs, scheduler=cluster.scheduler_address, timings=False)
    assert [r.ran for r in both] == [i % 2 == 1 for i in range(16)]
    again = sweep(jobs, runs, workers=1, timings=False)  # and back: nothing left to run
    assert not any(r.ran for r in again)
    assert [r.path.read_bytes() for r in both] == [r.path.read_bytes() for r in local]
    assert [r.path.name for r in first] == [r.path.name for r in both[::2]]


def test_an_unreachable_scheduler_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("handreplay.replay.sweep.SCHEDULER_TIMEOUT_S", 1)
    argv = ["sweep", str(BUNDLED_DEMO), "--out", str(tmp_path / "o"), "--trackers", "lm-free", "--occlude", "none",
            "--frames", "0:4", "--scheduler", "tcp://127.0.0.1:9"]
    assert replay_main(argv) == 2
    assert "--scheduler tcp://127.0.0.1:9: cannot reach the Dask scheduler" in one_line_error(capsys)
