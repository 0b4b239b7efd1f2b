"""Issue 23, classes 7 and 10: sizes with a bound, values never silently reinterpreted."""

from __future__ import annotations

from pathlib import Path

import pytest
from support import one_line_error

from handreplay.replay.cli import main as replay_main
from handreplay.replay.runner import MAX_SEED

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


@pytest.mark.parametrize("argv, words", [
    (["run", str(DEMO), "--particles", "1000000000"], "--particles must be 1 to 100,000"),
    (["run", str(DEMO), "--particles", "20000000"], "--particles must be 1 to 100,000"),
    (["run", str(DEMO), "--seed", str(2**70)], "unsigned 32-bit"),
    (["run", str(DEMO), "--seed", str(MAX_SEED + 1)], "unsigned 32-bit"),
    (["run", str(DEMO), "--occlude", "drop=0.4,drop=0.5"], "'drop' is given twice"),
    (["run", str(DEMO), "--occlude", "fingers=0.1:5,drop=0.2,fingers=0.3:5"], "'fingers' is given twice"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--seeds", f"0,{2**70}"], "unsigned 32-bit"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--particles", "20000000"], "--particles must be 1 to 100,000"),
    (["sweep", str(DEMO), "--out", "{tmp}/s", "--occlude", "drop=0.4,drop=0.5"], "'drop' is given twice"),
    (["train", str(DEMO), "--out", "{tmp}/p.npz", "--seed", str(2**70)], "unsigned 32-bit"),
])
def test_values_out_of_range_or_repeated_are_refused(tmp_path: Path, argv: list[str], words: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    if argv[0] == "run":
        argv += ["--no-rrd", "--out", str(tmp_path / "r.mcap")]
    assert replay_main(argv) == 2
    assert words in one_line_error(capsys)
    assert not any(p.is_file() for p in tmp_path.rglob("*"))


def test_the_largest_seed_and_repeated_list_terms_are_accepted(tmp_path: Path) -> None:
    out = tmp_path / "r.mcap"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "0:5", "--seed", str(MAX_SEED),
                        "--occlude", "blackout=1-2,blackout=3-4", "--no-rrd", "--out", str(out)]) == 0
