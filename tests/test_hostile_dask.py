"""Issue 23, class 8: ``replay sweep --scheduler`` with what is not a Dask scheduler, on 127.0.0.1 only.

Every failure is one line within ~15 s (the probe's 10 s and the interpreter's start), no
traceback, no hang: a malformed address at once, a refused port, a silent TCP listener, an HTTP
server. A real scheduler on TCP passes the probe.
"""

from __future__ import annotations

import http.server
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from handreplay.replay.sweep import probe_scheduler

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"
LIMIT_S = 60  # generous: the command itself gives up after about 10 s


def _sweep(tmp_path: Path, address: str) -> tuple[int, str, float]:
    start = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "handreplay.replay.cli", "sweep", str(DEMO), "--out",
                          str(tmp_path / "s"), "--trackers", "lm-free", "--frames", "0:4", "--scheduler", address],
                         capture_output=True, text=True, timeout=LIMIT_S)
    return out.returncode, out.stderr, time.monotonic() - start


@contextmanager
def _listener(greeting: bytes = b"") -> Iterator[int]:
    """A TCP listener on 127.0.0.1 (its port) that accepts every connection and sends it ``greeting`` at once,
    then nothing more; each connection stays open until the listener closes."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    accepted: list[socket.socket] = []
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                conn = server.accept()[0]
            except OSError:
                continue
            accepted.append(conn)
            if greeting:
                conn.sendall(greeting)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1]
    finally:
        stop.set()
        thread.join(5)
        for conn in accepted:
            conn.close()
        server.close()


@pytest.fixture
def silent_port() -> Iterator[int]:
    with _listener() as port:  # and never a byte back
        yield port


@pytest.fixture
def http_port() -> Iterator[int]:
    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Quiet)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address[1]
    server.shutdown()
    server.server_close()


@pytest.fixture
def garbage_port() -> Iterator[int]:
    """A listener that answers every connection at once with an HTTP error, as a transparent proxy in front
    of a firewalled address does: a Dask peer reads "HTTP/1.1" as a count of about 3.5e18 frames."""
    with _listener(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n") as port:
        yield port


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("address, words", [
    ("garbage", "expected a Dask scheduler address tcp://HOST:PORT"),
    ("tcp://127.0.0.1", "expected a Dask scheduler address tcp://HOST:PORT"),
    ("tcp://127.0.0.1:70000", "PORT 1 to 65535"),
    ("http://127.0.0.1:8786", "expected a Dask scheduler address tcp://HOST:PORT"),
])
def test_a_malformed_address_is_one_line_at_once(tmp_path: Path, address: str, words: str) -> None:
    rc, err, _ = _sweep(tmp_path, address)
    assert rc == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "s").exists()


def test_a_refused_port_is_one_line(tmp_path: Path) -> None:
    rc, err, _ = _sweep(tmp_path, f"tcp://127.0.0.1:{_free_port()}")
    assert rc == 2 and "connection refused" in err and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("listener", ["silent_port", "http_port", "garbage_port"])
def test_a_listener_that_is_not_a_scheduler_is_one_line_not_a_hang(tmp_path: Path, listener: str,
                                                                   request: pytest.FixtureRequest) -> None:
    port = request.getfixturevalue(listener)
    rc, err, _ = _sweep(tmp_path, f"tcp://127.0.0.1:{port}")
    assert rc == 2 and "Traceback" not in err, err
    assert "no Dask scheduler answered" in err or "not in Dask's protocol" in err, err
    assert "allocate" not in err and len(err.strip().splitlines()) == 1, err  # no numpy MemoryError text


def test_a_scheduler_on_tcp_passes_the_probe() -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp://",
                                  host="127.0.0.1", dashboard_address=None, silence_logs=50) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        probe_scheduler(cluster.scheduler_address)
        worker = next(iter(cluster.workers.values())).address
        with pytest.raises(Exception, match="not a Dask scheduler"):
            probe_scheduler(worker)
