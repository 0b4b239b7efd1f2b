"""handreplay: record, replay and debug 3D hand trackers with learnt action priors.

The public API (docs/API.md)::

    import handreplay as hr

    recording = hr.read_recording(hr.demo_recording())   # the bundled demo, from any folder
    summary = hr.run(hr.RunSpec(hr.demo_recording(), tracker="lm", frames="0:100", out="demo-lm.run.mcap",
                                rerun="none"))
    metrics = hr.evaluate_file("demo-lm.run.mcap")

Recordings: ``read_recording``, ``write_recording``, ``RecordingReader``, ``Recording``, and
``demo_recording()``, the bundled demo's path (a ``RunSpec`` without a recording replays it too).
Trackers: ``make_tracker``, ``TRACKERS``, ``Observation``. Priors: ``load_priors``,
``save_priors``, ``train_priors``, ``TrainingSource``, ``TrainSpec``/``train``. Runs:
``RunSpec``, ``prepare``, ``execute``, ``run``, ``read_run``. Evaluation: ``evaluate``,
``evaluate_file``, ``aggregate``. Sweeps: ``grid``, ``sweep``. Errors: ``InputError``.

The distribution installs one import name. Its subpackages live in the repository's top-level
folders (``schemas/``, ``tracking/``, ``common/``, ``formats/``, ``recorder/``, ``replay/``), linked
from ``handreplay/`` in a checkout, and are installed as ``handreplay.schemas``, ``handreplay.tracking``,
``handreplay.common``, ``handreplay.formats``, ``handreplay.recorder`` and ``handreplay.replay``.
Names load on first use, so ``import handreplay`` (and the CLIs' ``--help``) stays fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_PUBLIC = {
    # name: module that defines it
    "InputError": "handreplay.common.errors",
    "Recording": "handreplay.formats.recording",
    "RecordingReader": "handreplay.formats.recording_io",
    "read_recording": "handreplay.formats.recording_io",
    "write_recording": "handreplay.formats.recording_io",
    "demo_recording": "handreplay.formats.bundled",
    "Camera": "handreplay.tracking.camera",
    "Observation": "handreplay.tracking.tracker",
    "TRACKERS": "handreplay.tracking.registry",
    "make_tracker": "handreplay.tracking.registry",
    "Priors": "handreplay.formats.priors_file",
    "TrainingSource": "handreplay.replay.training",
    "load_priors": "handreplay.formats.priors_file",
    "save_priors": "handreplay.formats.priors_file",
    "train_priors": "handreplay.replay.training",
    "RunSpec": "handreplay.replay.pipeline",
    "Prepared": "handreplay.replay.pipeline",
    "TrainSpec": "handreplay.replay.pipeline",
    "execute": "handreplay.replay.pipeline",
    "prepare": "handreplay.replay.pipeline",
    "run": "handreplay.replay.pipeline",
    "train": "handreplay.replay.pipeline",
    "Summary": "handreplay.replay.runner",
    "Run": "handreplay.formats.run_file",
    "read_run": "handreplay.formats.run_file",
    "RunMetrics": "handreplay.replay.evaluate",
    "aggregate": "handreplay.replay.evaluate",
    "evaluate": "handreplay.replay.evaluate",
    "evaluate_file": "handreplay.replay.evaluate",
    "grid": "handreplay.replay.sweep",
    "sweep": "handreplay.replay.sweep",
}
__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name == "__version__":
        from handreplay.common.cli import package_version

        return package_version()
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'handreplay' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:  # what type checkers and IDEs see
    from handreplay.common.errors import InputError
    from handreplay.formats.bundled import demo_recording
    from handreplay.formats.recording_io import RecordingReader, read_recording, write_recording
    from handreplay.formats.recording import Recording
    from handreplay.replay.evaluate import RunMetrics, aggregate, evaluate, evaluate_file
    from handreplay.replay.pipeline import Prepared, RunSpec, TrainSpec, execute, prepare, run, train
    from handreplay.formats.priors_file import Priors, load_priors, save_priors
    from handreplay.replay.training import TrainingSource, train_priors
    from handreplay.formats.run_file import Run, read_run
    from handreplay.replay.runner import Summary
    from handreplay.replay.sweep import grid, sweep
    from handreplay.tracking.camera import Camera
    from handreplay.tracking.tracker import Observation
    from handreplay.tracking.registry import TRACKERS, make_tracker
