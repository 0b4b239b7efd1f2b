"""Both command lines: help, no command, and a closed stdout pipe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from handreplay.recorder.cli import main as recorder_main
from handreplay.replay.cli import main as replay_main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("main", [recorder_main, replay_main])
def test_no_command_prints_help_and_exits_2(main, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert "usage:" in capsys.readouterr().err


@pytest.mark.parametrize(("main", "commands"), [
    (recorder_main, ["info", "synth", "import", "video"]),
    (replay_main, ["train", "view"]),
])
def test_help_lists_every_command(main, commands: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert all(f"    {name}" in out for name in commands), out


_CHATTY = """
import argparse, sys
from handreplay.common.cli import run_cli
parser = argparse.ArgumentParser(prog="chatty")
parser.set_defaults(func=lambda args: [print("line", i) for i in range(200_000)] and 0)
sys.exit(run_cli(parser, []))
"""


def test_closed_pipe_is_not_a_traceback() -> None:
    # `recorder info FILE | head -1`: the reader goes away while we still write (far more than a pipe buffer).
    proc = subprocess.Popen([sys.executable, "-c", _CHATTY], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None and proc.stderr is not None
    assert proc.stdout.readline() == b"line 0\n"
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0, err
    assert err == ""
