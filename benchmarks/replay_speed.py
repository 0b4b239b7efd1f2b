"""The speed ``replay run`` prints, measured through its own path: the figure every tracker benchmark reports.

``replay_run_fps`` runs ``replay.pipeline.run`` on the ``RunSpec`` that ``replay run RECORDING --tracker
NAME --particles N --force`` builds (the supervisor with its shape source and lost-track recovery,
the run file with its Foxglove views, the .rrd unless ``rrd=False``; the recording read and checked
as the command reads it) in a temporary folder, and returns the two speeds of the run's summary:
frames per second of tracking and with the outputs, exactly what the command prints. The kernels
are compiled before the first frame and their compile is left out (``replay.runner.warm_up``), so
the first run of a fresh process measures what the others do. No process tuning: the command
applies none.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from handreplay.replay.pipeline import RunSpec, run


def replay_run_fps(recording: str | os.PathLike[str], tracker: str, *, particles: int = 1000,
                   frames: int | None = None, rrd: bool = True, out_dir: Path | None = None) -> tuple[float, float]:
    """(frames/s tracking, frames/s with outputs) of one ``replay run`` of ``tracker`` over ``recording``
    (its first ``frames`` frames when given), as the command prints them. The outputs go to ``out_dir``
    (``bench.run.mcap``, ``bench.rrd``) when given, else to a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) if out_dir is None else out_dir
        spec = RunSpec(Path(recording), tracker=tracker, particles=particles,
                       frames=None if frames is None else f"0:{frames}", out=folder / "bench.run.mcap",
                       rerun="file" if rrd else "none", rrd=folder / "bench.rrd", force=True)
        summary = run(spec).to_dict()
    return float(summary["tracking_fps"]), float(summary["wall_fps"])


def load() -> str:
    """The load averages (1, 5, 15 minutes) and the cores: every speed depends on what else runs."""
    return "load {:.2f} {:.2f} {:.2f} on {} cores".format(*os.getloadavg(), os.cpu_count())
