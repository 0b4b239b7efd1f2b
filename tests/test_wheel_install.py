"""The wheel installed into a fresh virtual environment beside PyPI's ``schemas`` package runs the demo (issue 13).

Our folders install under one name, ``handreplay``; a site-packages that also holds PyPI's ``schemas`` (a
different project with our old top-level name) must not break ``replay run`` or ``recorder info``. The new
environment gets the wheel and PyPI's ``schemas`` (``pip --python``, no dependencies); the third-party
dependencies come from this environment's site-packages through a ``.pth`` line (a plain path: its editable
``handreplay`` hook is not loaded). Skips when the package registry cannot be reached.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from support import build_wheel

ROOT = Path(__file__).resolve().parents[1]
PYPI_SCHEMAS = "schemas"
"""PyPI's ``schemas`` (a JSON-schema library): the package that once overwrote ours."""


def _pip(python: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pip", "--python", str(python), *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_the_wheel_beside_pypis_schemas_runs_the_demo(tmp_path: Path) -> None:
    probe = subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q", "-d", str(tmp_path / "dl"),
                            PYPI_SCHEMAS], capture_output=True, text=True, timeout=120)
    if probe.returncode != 0:
        pytest.skip(f"the package registry is unreachable (pip download {PYPI_SCHEMAS}: "
                    f"{(probe.stderr.strip().splitlines() or ['?'])[-1]})")
    wheel = build_wheel(ROOT, tmp_path)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "deps-from-the-test-env.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    for what in ([PYPI_SCHEMAS], [str(wheel)]):
        out = _pip(python, "install", "--no-deps", "-q", *what)
        assert out.returncode == 0, out.stderr
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["MPLBACKEND"] = "Agg"

    def run(*argv: str) -> str:
        out = subprocess.run(list(argv), capture_output=True, text=True, cwd=tmp_path, env=env, timeout=300)
        assert out.returncode == 0, out.stderr
        return out.stdout

    # PyPI's schemas is Python 2 code (it does not even import): found, not imported.
    where = run(str(python), "-c", "import importlib.util, handreplay, handreplay.schemas as ours; "
                "print(importlib.util.find_spec('schemas').origin); print(handreplay.__file__); "
                "print(ours.TOPIC_KEYPOINTS)").splitlines()
    assert where[0] == str(site / "schemas" / "__init__.py")  # PyPI's schemas, installed as top-level `schemas`
    assert where[1].startswith(str(site)), where  # our package from the wheel, not the checkout
    assert where[2] == "/hand/keypoints"
    demo = run(str(python), "-c", "import handreplay.replay.pipeline as p; print(p.BUNDLED_DEMO)").strip()
    assert demo.startswith(str(site))
    assert "frames" in run(str(venv / "bin" / "recorder"), "info", demo)
    out = run(str(venv / "bin" / "replay"), "run", "--tracker", "lm", "--frames", "0:15", "--no-rrd",
              "--out", "demo.run.mcap")
    assert "lm on demo.mcap: 15 frames" in out and (tmp_path / "demo.run.mcap").is_file()
    # The example of examples/, against the installed package.
    out = run(str(python), str(ROOT / "examples" / "track_demo.py"), "ex", "0:15")
    assert (tmp_path / "ex" / "error_over_time.png").stat().st_size > 0 and "lm: 15 frames" in out
