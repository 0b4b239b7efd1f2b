"""A command line that answers at once (issue 26): help, the version, argument errors and a missing input
load none of the heavy libraries. Each case runs the CLI's ``main`` in a fresh interpreter and lists the
heavy modules it left in ``sys.modules``; timings are not asserted (the machine is shared)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "scipy", "numba", "rerun", "cv2", "matplotlib", "mcap")

_CHILD = """
import json, sys
from handreplay.{cli}.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exit:
    code = exit.code
heavy = sorted(name for name in {heavy!r} if name in sys.modules)
print("\\n" + json.dumps({{"code": code, "heavy": heavy}}))
"""

REPLAY_COMMANDS = ("run", "train", "train-shape", "view", "diff", "lineage", "recover", "eval", "sweep")
RECORDER_COMMANDS = ("info", "synth", "import", "video", "dataset")

CASES = [
    ("replay", ["--help"], 0), ("replay", ["--version"], 0), ("replay", [], 2),
    *[("replay", [c, "--help"], 0) for c in REPLAY_COMMANDS],
    ("replay", ["run", "x.mcap", "--tracker", "nope"], 2),  # a mistyped tracker name
    ("replay", ["run", "--no-such-flag"], 2),
    ("replay", ["sweep", "--out", "d", "--shape", "nope"], 2),
    ("replay", ["run", "missing.mcap"], 2),  # missing inputs
    ("replay", ["view", "missing.mcap"], 2),
    ("replay", ["lineage", "missing.mcap"], 2),
    ("replay", ["diff", "missing.mcap", "missing-too.mcap"], 2),
    ("replay", ["recover", "missing.mcap", "out.mcap"], 2),
    ("replay", ["train", "--info", "missing.npz"], 2),
    ("replay", ["train-shape", "--info", "missing.npz"], 2),
    ("recorder", ["--help"], 0), ("recorder", ["--version"], 0), ("recorder", [], 2),
    *[("recorder", [c, "--help"], 0) for c in RECORDER_COMMANDS],
    *[("recorder", ["import", kind, "--help"], 0) for kind in ("joints", "stb", "openpose")],
    *[("recorder", ["dataset", sub, "--help"], 0)
      for sub in ("status", "commit", "log", "diff", "tag", "verify", "clean")],
    ("recorder", ["synth", "--no-such-flag"], 2),
    ("recorder", ["synth", "--out", "x.mcap", "--preset", "nope"], 2),
    ("recorder", ["info", "missing.mcap"], 2),
    ("recorder", ["video", "missing.mp4", "--out", "out.mcap"], 2),
    ("replay", ["live", "--help"], 0), ("replay", ["live", "missing.mp4", "--out", "out.mcap", "--track", "lm"], 2),
    ("recorder", ["live", "--help"], 0), ("recorder", ["live", "missing.mp4", "--out", "out.mcap"], 2),
]


@pytest.mark.parametrize(("cli", "argv", "code"), CASES, ids=[" ".join([c, *a]) for c, a, _ in CASES])
def test_answers_without_the_heavy_libraries(cli: str, argv: list[str], code: int, tmp_path: Path) -> None:
    # In tmp_path, so that the missing files are missing and nothing is written into the checkout.
    proc = subprocess.run([sys.executable, "-c", _CHILD.format(cli=cli, heavy=HEAVY), *argv], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result == {"code": code, "heavy": []}, proc.stderr
    if code == 2 and argv and "missing" in " ".join(argv):
        assert proc.stderr.count("\n") == 1 and ": no such" in proc.stderr, proc.stderr  # one line, as before

