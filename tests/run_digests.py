"""Digests of every tracker's run on the bundled demo: the regression guard of a refactor.

A digest covers what a run computes, frame by frame: the estimate (pose, joints, keypoints,
model, phase, latent), the switching decision with its evidence and posterior, the particle
cloud kept in the file (pf) or the per-model fits (lm), shape changes, lost-track recoveries
and the smoothed estimates. It leaves out what names the code rather than the computation
(the lineage: code version, run id, paths) and compute times (``--no-timings`` records 0).

Floats enter the digest at 10 significant digits: two runs of the same arithmetic agree, and a
change of the arithmetic (a reordered sum, another optimiser step) shows, while the last bit
that another CPU's vectorised libm may change does not.

Rewrite the stored digests only when a change is meant to change what trackers compute, and
say so in the commit::

    python tests/run_digests.py --write      # tests/data/run_digests.json
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"
STORED = Path(__file__).resolve().parent / "data" / "run_digests.json"
FRAMES = "0:200"
OCCLUSION = "fingers=0.4:15"

CASES: dict[str, list[str]] = {
    "pf": ["--tracker", "pf", "--particles", "300"],
    "lm": ["--tracker", "lm"],
    "pf-free": ["--tracker", "pf-free", "--particles", "300"],
    "lm-free": ["--tracker", "lm-free"],
    "pf-thesis": ["--tracker", "pf-thesis", "--particles", "300"],
    "lm-thesis": ["--tracker", "lm-thesis"],
    "lm-angles": ["--tracker", "lm-angles"],
    "lm-angles+pose": ["--tracker", "lm-angles+pose"],
    "lm-angles+action": ["--tracker", "lm-angles+action"],
    "lm --smooth lag=10": ["--tracker", "lm", "--smooth", "lag=10"],
    "pf --smooth": ["--tracker", "pf", "--particles", "300", "--smooth"],
    "lm-free --shape estimate": ["--tracker", "lm-free", "--shape", "estimate"],
    "pf-free --shape default --no-recovery": ["--tracker", "pf-free", "--particles", "300", "--shape", "default",
                                              "--no-recovery"],
}
"""Case name -> ``replay run`` arguments; every case also gets the demo, FRAMES, OCCLUSION, seed 3."""


def _tokens(value: Any) -> Iterator[str]:
    """A canonical text of ``value``: dataclasses, mappings, sequences, arrays and numbers."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            yield f.name
            yield from _tokens(getattr(value, f.name))
    elif isinstance(value, dict):
        for key in sorted(value, key=str):
            yield str(key)
            yield from _tokens(value[key])
    elif isinstance(value, np.ndarray):
        yield f"{value.dtype.kind}{value.shape}"
        yield from (_number(x) for x in value.ravel().tolist())
    elif isinstance(value, (list, tuple)):
        yield f"[{len(value)}"
        for item in value:
            yield from _tokens(item)
    elif isinstance(value, (bool, int, float, np.floating, np.integer)) or value is None:
        yield _number(value)
    else:
        yield repr(value)


def _number(x: Any) -> str:
    if isinstance(x, (bool, type(None))):
        return repr(x)
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{float(x):.10g}"


def run_digest(path: Path) -> str:
    """The digest of a run file's computed content (see the module docstring)."""
    from handreplay.formats.run_file import iter_run_frames, read_run

    h = hashlib.sha256()
    for frame in iter_run_frames(path):
        for token in _tokens((frame.frame, frame.timestamp_ns, frame.estimate, frame.hidden)):
            h.update(token.encode())
            h.update(b"\x00")
    run = read_run(path)
    summary = {k: v for k, v in run.summary.items() if "fps" not in k and "seconds" not in k}
    for token in _tokens((run.smoothed, summary)):
        h.update(token.encode())
        h.update(b"\x00")
    return h.hexdigest()


def case_digest(name: str, tmp: Path, frames: str = FRAMES) -> str:
    """Run case ``name`` in-process through ``replay run`` and digest its run file."""
    from handreplay.replay.cli import main

    out = tmp / (name.replace(" ", "_").replace("=", "-") + ".run.mcap")
    argv = ["run", str(DEMO), *CASES[name], "--frames", frames, "--occlude", OCCLUSION, "--seed", "3",
            "--no-timings", "--no-rrd", "--out", str(out), "--force"]
    code = main(argv)
    if code != 0:
        raise RuntimeError(f"replay {' '.join(argv)} exited {code}")
    return run_digest(out)


def stored() -> dict[str, str]:
    return dict(json.loads(STORED.read_text())["digests"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--write", action="store_true", help=f"store the digests in {STORED.relative_to(ROOT)}")
    parser.add_argument("--frames", default=FRAMES,
                        help=f"frames of the demo (default {FRAMES}; another range prints, never stores)")
    parser.add_argument("cases", nargs="*", help="case names (default: all)")
    args = parser.parse_args(argv)
    if args.write and args.frames != FRAMES:
        parser.error(f"--write stores digests of frames {FRAMES} only")
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        digests = {name: case_digest(name, Path(tmp), args.frames) for name in (args.cases or CASES)}
    old = stored() if STORED.exists() and args.frames == FRAMES else {}
    for name, digest in digests.items():
        print(f"{digest[:16]}  {'same' if old.get(name) == digest else 'CHANGED'}  {name}")
    if args.write:
        STORED.parent.mkdir(exist_ok=True)
        STORED.write_text(json.dumps({"frames": FRAMES, "occlusion": OCCLUSION, "seed": 3,
                                      "digests": {**old, **digests}}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
