"""Progress: a tqdm bar on a terminal; off one, plain lines every period with an estimate of the time left,
quiet for short work; nothing where not shown; and no other mechanism in the package."""

from __future__ import annotations

import ast
import io
from pathlib import Path

from handreplay.common.progress import LineProgress, progress


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_lines_every_period_with_the_time_left_and_a_last_line() -> None:
    out, clock = io.StringIO(), _Clock()
    with LineProgress(10, "sweep", "run", file=out, every_s=30.0, clock=clock) as bar:
        for _ in range(4):
            clock.t += 20.0  # 20 s a run
            bar.update(1)
            bar.set_postfix({"ran": bar.n, "reused": 0})
    lines = out.getvalue().splitlines()
    # Lines at 40 s (2 runs) and 80 s (4 runs): 30 s apart at least; then the closing line.
    assert lines == ["sweep: 2/10 runs (20%), 40s elapsed, about 2m40s left [ran 1, reused 0]",
                     "sweep: 4/10 runs (40%), 1m20s elapsed, about 2m00s left [ran 3, reused 0]",
                     "sweep: 4/10 runs in 1m20s [ran 4, reused 0]"]


def test_short_work_prints_nothing() -> None:
    out, clock = io.StringIO(), _Clock()
    with LineProgress(3, "pf demo.mcap", "frame", file=out, every_s=30.0, clock=clock) as bar:
        for _ in range(3):
            clock.t += 1.0
            bar.update(1)
    assert out.getvalue() == ""


def test_a_file_gets_lines_not_a_bar() -> None:
    assert isinstance(progress(5, "x", "run", file=io.StringIO()), LineProgress)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_a_long_loop_prints_a_line_every_period() -> None:
    out, clock = io.StringIO(), _Clock()
    with progress(None, "import joints", "seq", file=out, every_s=30.0, clock=clock) as bar:
        for _ in range(100):
            clock.t += 1.0  # 100 s of work, one unit a second
            bar.update(1)
    lines = out.getvalue().splitlines()
    assert lines == ["import joints: 30 seqs, 30s elapsed", "import joints: 60 seqs, 1m00s elapsed",
                     "import joints: 90 seqs, 1m30s elapsed", "import joints: 100 seqs in 1m40s"]


def test_bytes_are_counted_with_si_prefixes() -> None:
    out, clock = io.StringIO(), _Clock()
    with progress(4_000_000_000, "hashing", "B", unit_scale=True, file=out, every_s=30.0, clock=clock) as bar:
        clock.t += 40.0
        bar.update(1_234_000_000)
    assert out.getvalue().splitlines()[0] == "hashing: 1.23G/4GB (31%), 40s elapsed, about 1m30s left"


def test_a_terminal_gets_a_tqdm_bar() -> None:
    from tqdm import tqdm

    out = _Terminal()
    with progress(5, "sweep", "run", file=out) as bar:
        assert isinstance(bar, tqdm)
        bar.update(2)
        bar.refresh()  # tqdm redraws at most every 0.1 s on its own
        drawn = out.getvalue()
    assert "\r" in drawn and "sweep" in drawn and "2/5" in drawn


def test_show_false_shows_nothing_on_a_terminal_or_off_one() -> None:
    for out in (io.StringIO(), _Terminal()):
        with progress(5, "x", "run", file=out, show=False) as bar:
            bar.update(5)
            bar.set_postfix({"ran": 5})
        assert out.getvalue() == ""


def test_no_command_draws_a_bar_of_its_own() -> None:
    """One mechanism: only common/progress.py imports tqdm (a raw bar prints nothing off a terminal)."""
    root = Path(__file__).resolve().parents[1]
    importers = set()
    for package in ("schemas", "tracking", "common", "formats", "recorder", "replay"):
        for path in (root / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(name.split(".")[0] == "tqdm" for name in names):
                    importers.add(path.relative_to(root).as_posix())
    assert importers == {"common/progress.py"}
