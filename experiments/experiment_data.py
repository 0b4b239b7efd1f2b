"""The data an experiment runs on: real data sets imported and priors trained into a cache folder.

DexYCB and STB are imported from the data folder (``$HANDREPLAY_DATA``, by default ``shared/data``
beside the checkout) into the cache, and each DexYCB experiment's priors trained on its training
subjects; every step is skipped when its output exists from the same inputs AND the same code, so a
second ``experiments/report.py`` only sweeps, and a change to the code that writes a recording or
trains priors redoes them (the cache keys carry ``code_digest`` of those modules: a cached import
from older code would otherwise give RESULTS.md hashes that a fresh clone cannot reproduce).
``prepare_views`` makes the N-camera copies that ``[views]`` asks for, each in a cache folder of its own.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shlex
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from experiment_grid import Experiment, first_of_each_pair

from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.formats.priors_file import FORMAT_VERSION as PRIORS_FORMAT_VERSION
from handreplay.replay.pipeline import TrainSpec, train

ROOT = Path(__file__).resolve().parents[1]
"""The checkout: the experiment file's ``recordings`` and ``priors`` paths are relative to it."""
DEFAULT_DATA = ROOT.parent / "shared" / "data"
"""Where CI keeps the real data beside the checkout (``$HANDREPLAY_DATA`` overrides)."""
DEFAULT_CACHE = Path.home() / ".cache" / "handreplay" / "experiments"
IMPORT_CODE = ("recorder/importers", "formats/recording.py", "formats/recording_writer.py", "tracking/ik.py",
               "tracking/hand_model.py", "tracking/kernels", "tracking/rotations.py", "tracking/camera.py",
               "schemas/v1")
"""What an imported recording's bytes depend on: the importers, the writer, the model fit and the schema."""
TRAIN_CODE = ("replay/training.py", "replay/pipeline.py", "formats/priors_file.py", "formats/model_check.py",
              "formats/recording_reader.py", "common/npz.py", "tracking/ppca.py", "tracking/alignment.py",
              "tracking/motion_model.py", "tracking/pose_prior.py")
"""What trained priors depend on, beyond the recordings they are trained on."""
SYNTH_CODE = (*IMPORT_CODE, "recorder/synth", "recorder/commands/synth.py")
"""What a synthetic recording's bytes depend on: the generator and its command, beyond an import's."""


def code_digest(parts: Sequence[str]) -> str:
    """sha256 (first 12 hex digits) of the source files under ``parts`` (files or folders of the checkout)."""
    digest = hashlib.sha256()
    for part in parts:
        path = ROOT / part
        for file in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(file.relative_to(ROOT).as_posix().encode() + b"\0" + file.read_bytes())
    return digest.hexdigest()[:12]


def prepare_experiment(spec: Mapping[str, Any], config: Mapping[str, Any], data: Path, cache: Path, *, jobs: int,
            log: Callable[[str], None]) -> Experiment:
    """The recordings and priors of one experiment (importing and training into ``cache`` if needed)."""
    name = str(spec["name"])
    exp = Experiment(name, str(spec.get("title", name)), str(spec.get("about", "")), [], None, spec.get("frames"),
                   spec.get("plot_occlusion"), spec)
    if "data" not in spec:
        exp.recordings = [ROOT / p for p in spec["recordings"]]
    else:
        source = data / str(spec["data"])
        if not source.is_dir():
            exp.skipped = f"data not found at {source} (give --data or $HANDREPLAY_DATA)"
            log(f"skipping {name}: {exp.skipped}")
            return exp
        exp.inputs.update({f"{spec['data']}/{p.name}": sha256_file(p) for p in sorted(source.iterdir())
                           if p.suffix in (".npz", ".csv")})
        if spec["data"].startswith("dexycb"):
            _prepare_dexycb(exp, spec, source, cache, jobs, log)
        else:
            _prepare_stb(exp, spec, source, cache, log)
    priors = spec.get("priors")
    if isinstance(priors, str) and priors.startswith("@"):
        exp.priors = _trained_priors_path(cache, spec_named(config, priors[1:]))
        if not exp.priors.is_file():
            exp.skipped = f"needs the priors of experiment {priors[1:]}, which were not trained"
    elif priors:
        exp.priors = ROOT / priors
    if exp.priors is not None:
        exp.inputs[f"priors {exp.priors.name}"] = sha256_file(exp.priors)
    if exp.skipped is None:
        limit = spec.get("max_sequences")
        exp.recordings = exp.recordings[:limit] if limit else exp.recordings
        for p in exp.recordings:
            exp.inputs[p.name] = sha256_file(p)
            exp.spans[p.name] = _span(p)
    return exp


def spec_named(config: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    for spec in config["experiment"]:
        if spec["name"] == name:
            return spec
    raise InputError(f"no experiment named {name!r} (priors = '@{name}')")


def _trained_priors_path(cache: Path, spec: Mapping[str, Any]) -> Path:
    return cache / f"{spec['name']}-priors-{_digest(_train_argv_core(spec))}.npz"


def _digest(value: Any) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:10]


def _train_argv_core(spec: Mapping[str, Any]) -> dict[str, Any]:
    core = {k: spec.get(k) for k in ("data", "objects", "train_subjects", "noise_px", "train_per_pair")}
    core["priors_format"] = PRIORS_FORMAT_VERSION  # a new format retrains
    core["code"] = [code_digest(IMPORT_CODE), code_digest(TRAIN_CODE)]  # new recordings or training retrain
    return core


def _subjects(values: Sequence[str]) -> str:
    return ",".join(str(int(v)) for v in values)


def _import(argv: list[str], out: Path, marker: Path, log: Callable[[str], None],
            action: Callable[[], None], code: Sequence[str] = IMPORT_CODE) -> None:
    """``action()`` (the import that ``recorder ARGV`` runs) unless ``marker`` says a finished import of the same
    command by the same code (``code_digest(code)``) is in ``out``; the marker then records both."""
    key = {"argv": argv, "code": code_digest(code)}
    if out.exists() and marker.is_file() and json.loads(marker.read_text()) == key:
        return
    log(f"recorder {shlex.join(argv)}")
    action()
    marker.write_text(json.dumps(key))


def _import_joints(source: Path, out: Path, *, subjects: str, objects: str, noise_px: float, jobs: int,
                   log: Callable[[str], None], cameras: int = 1) -> None:
    """``recorder import joints SOURCE --subject S --object O --noise-px N [--cameras C] --out OUT --force``, as a
    library call."""
    from handreplay.recorder.importers import joints, shared

    archive = joints.load_archive(source)
    seqs = joints.select(archive, subjects=shared.parse_list([subjects]), objects=shared.parse_list([objects]),
                         sides=[], limit=None)
    summary = joints.import_archive(archive, seqs, out, joints.JointsImportOptions(noise_px=noise_px, cameras=cameras),
                                    force=True, jobs=jobs)
    log(f"imported {sum(summary.sequences.values())} recordings ({sum(summary.frames.values())} frames) into {out}")


def _import_stb(source: Path, out: Path, *, noise_px: float, stereo: bool = False) -> None:
    """``recorder import stb SOURCE --noise-px N [--stereo] --out OUT --force``, as a library call."""
    from handreplay.formats.recording_io import write_recording
    from handreplay.recorder.importers import stb

    recording = stb.stb_recording(stb.load_stb(source), stb.StbImportOptions(noise_px=noise_px, stereo=stereo))
    write_recording(out, recording, overwrite=True)


def _prepare_dexycb(exp: Experiment, spec: Mapping[str, Any], source: Path, cache: Path, jobs: int,
                    log: Callable[[str], None]) -> None:
    objects = ",".join(spec["objects"])
    noise = str(spec.get("noise_px", 0))
    common = ["import", "joints", str(source), "--object", objects, "--noise-px", noise]
    train_dir, test_dir = cache / f"{exp.name}-train", cache / f"{exp.name}-test"
    for folder, subjects in ((train_dir, spec["train_subjects"]), (test_dir, spec["test_subjects"])):
        folder.mkdir(parents=True, exist_ok=True)
        _import([*common, "--subject", _subjects(subjects), "--out", str(folder)], folder, folder / ".imported.json",
                log, lambda folder=folder, subjects=subjects: _import_joints(
                    source, folder, subjects=_subjects(subjects), objects=objects, noise_px=float(noise), jobs=jobs,
                    log=log))
    priors = _trained_priors_path(cache, spec)
    if not priors.is_file():
        training = first_of_each_pair(sorted(train_dir.glob("*.mcap")), spec.get("train_per_pair"))
        log(f"replay train ({len(training)} recordings of subjects {_subjects(spec['train_subjects'])}) -> {priors}")
        trained = train(TrainSpec(tuple(training), priors, force=True))
        for note in trained.notes:
            log(note)
    exp.priors = priors
    exp.recordings = first_of_each_pair(sorted(test_dir.glob("*.mcap")), spec.get("test_per_pair"))


def _span(path: Path) -> tuple[int, int]:
    """(first frame with all 21 keypoints observed, frame count)."""
    from handreplay.formats.recording_io import read_recording

    keypoints = read_recording(path).keypoints
    visible = (keypoints[:, :, 2] > 0).all(axis=1)
    if not visible.any():
        raise InputError("no frame shows all 21 keypoints", path)
    return int(visible.argmax()), len(keypoints)


def _prepare_stb(exp: Experiment, spec: Mapping[str, Any], source: Path, cache: Path,
                 log: Callable[[str], None]) -> None:
    out = cache / f"{exp.name}.mcap"
    noise = str(spec.get("noise_px", 0))
    argv = ["import", "stb", str(source), "--noise-px", noise, "--out", str(out)]
    _import(argv, out, cache / f"{exp.name}.imported.json", log,
            lambda: _import_stb(source, out, noise_px=float(noise)))
    exp.recordings = [out]


def prepare_views(exp: Experiment, config: Mapping[str, Any], data: Path, cache: Path, *, jobs: int,
                  log: Callable[[str], None]) -> None:
    """``exp.views``: the recordings each camera count of ``[views.NAME]`` runs on, made into ``cache`` if needed.

    One camera: the experiment's own recordings (``per_pair`` of each DexYCB pair where given). N cameras:
    copies made the way the experiment's recordings were, with N cameras (``recorder synth ... --cameras N``
    from ``[views.NAME].synth``, the documented command of the one recording; ``recorder import joints ...
    --cameras N``; ``recorder import stb --stereo`` for STB's two), each in ``cache/NAME-camerasN/`` under the
    name of the recording whose camera 0 it repeats; ``exp.view_checks`` says whether camera 0 does.
    """
    spec = (config.get("views") or {}).get(exp.name)
    if exp.skipped is not None or not isinstance(spec, Mapping):
        return
    base = first_of_each_pair(exp.recordings, spec.get("per_pair"))
    for cameras in sorted(int(c) for c in spec["cameras"]):
        if cameras == 1:
            exp.views[1] = base
            continue
        folder = cache / f"{exp.name}-cameras{cameras}"
        folder.mkdir(parents=True, exist_ok=True)
        marker = folder / ".imported.json"
        if "data" not in exp.spec:
            _synth_copy(exp, spec, base, folder, cameras, log)
        elif str(exp.spec["data"]).startswith("dexycb"):
            objects, noise = ",".join(exp.spec["objects"]), str(exp.spec.get("noise_px", 0))
            subjects = _subjects(exp.spec["test_subjects"])
            argv = ["import", "joints", str(data / str(exp.spec["data"])), "--object", objects, "--noise-px", noise,
                    "--subject", subjects, "--cameras", str(cameras), "--out", str(folder)]
            _import(argv, folder, marker, log, functools.partial(
                _import_joints, data / str(exp.spec["data"]), folder, subjects=subjects, objects=objects,
                noise_px=float(noise), jobs=jobs, log=log, cameras=cameras))
        else:
            if cameras != 2:
                raise InputError(f"[views.{exp.name}] cameras {cameras}: STB is a stereo pair (1 or 2 cameras)")
            out, noise = folder / base[0].name, str(exp.spec.get("noise_px", 0))
            argv = ["import", "stb", str(data / str(exp.spec["data"])), "--noise-px", noise, "--stereo",
                    "--out", str(out)]
            _import(argv, out, marker, log, functools.partial(
                _import_stb, data / str(exp.spec["data"]), out, noise_px=float(noise), stereo=True))
        copies = [folder / p.name for p in base]
        missing = [p.name for p in copies if not p.is_file()]
        if missing:
            raise InputError(f"[views.{exp.name}]: the {cameras}-camera import lacks {', '.join(missing[:3])}", folder)
        exp.views[cameras] = copies
        exp.view_checks[cameras] = camera0_check(base, copies)
        for p in copies:
            exp.inputs[f"{cameras} cameras/{p.name}"] = sha256_file(p)


def _synth_copy(exp: Experiment, spec: Mapping[str, Any], base: Sequence[Path], folder: Path, cameras: int,
                log: Callable[[str], None]) -> None:
    """``recorder synth SYNTH --cameras N --out FOLDER/NAME --force``: the one recording again, in N cameras."""
    synth = spec.get("synth")
    if not isinstance(synth, list) or not all(isinstance(a, str) for a in synth) or len(base) != 1:
        raise InputError(f"[views.{exp.name}] needs synth = [the recorder synth options that made its one "
                         f"recording], e.g. ['--preset', 'demo'] (it has {len(base)} recording(s))")
    out = folder / base[0].name
    argv = ["synth", *synth, "--cameras", str(cameras), "--out", str(out), "--force"]
    _import(argv, out, folder / ".imported.json", log, lambda: _synth(argv), code=SYNTH_CODE)


def _synth(argv: list[str]) -> None:
    """``recorder ARGV`` for the ``synth`` command, in this process (without the CLI's signal handling, which is
    the report's; the command's one line of output left out)."""
    import argparse
    import contextlib
    import io

    from handreplay.recorder.commands import synth

    parser = argparse.ArgumentParser(prog="recorder")
    synth.add_parser(parser.add_subparsers())
    args = parser.parse_args(argv)
    with contextlib.redirect_stdout(io.StringIO()):
        args.func(args)


def camera0_check(base: Sequence[Path], copies: Sequence[Path]) -> tuple[int, int, float]:
    """(copies whose camera-0 keypoints equal their one-camera recording's, copies, the largest difference of
    their ground-truth joints in metres): an N-camera copy must repeat the one-camera recording in camera 0
    (docs/DATASETS.md), or its runs would not be the one-camera runs' twins."""
    import numpy as np

    from handreplay.formats.recording_io import read_recording

    same, worst = 0, 0.0
    for a, b in zip(base, copies, strict=True):
        one, many = read_recording(a), read_recording(b)
        same += int(one.keypoints.shape == many.keypoints.shape and np.array_equal(one.keypoints, many.keypoints))
        if one.joints is not None and many.joints is not None and one.joints.shape == many.joints.shape:
            worst = max(worst, float(np.nanmax(np.abs(one.joints - many.joints))))
        elif one.joints is not None or many.joints is not None:
            worst = float("inf")
    return same, len(copies), worst
