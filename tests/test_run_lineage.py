"""The run id (``replay/run_lineage.py``): the hash of a lineage's identity, the same bytes as ever."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from handreplay.replay.run_lineage import run_id

LINEAGE: dict[str, Any] = {
    "format": "handreplay.run", "format_version": 1,
    "input": {"path": "x.mcap", "resolved_path": "/data/x.mcap", "sha256": "ab" * 32, "dataset": None,
              "schema_version": 1, "subject": "s0", "source": "synth"},
    "priors": {"path": "p.npz", "sha256": "cd" * 32},
    "tracker": "pf", "settings": {"n_particles": 48, "a": [1, 2.5]}, "shape": None, "seed": 3,
    "occlusion": {"spec": "drop=0.4", "drop": 0.4}, "frames": [0, 100],
    "code_version": {"handreplay": "v1"}, "timings": True,
}
"""A fixed lineage; the ids below were computed from it by ``replay.runner.run_id`` before the run id
moved to ``replay.run_lineage`` (existing run files keep their names in a runs folder)."""
SHAPE_MODEL = {"source": "estimate", "recording_shape": "default", "hand_length_m": None,
               "model": {"path": "s.npz", "sha256": "ef" * 32}}


def _with(change: dict[str, Any]) -> dict[str, Any]:
    return {**copy.deepcopy(LINEAGE), **change}


def test_the_run_id_of_a_fixed_lineage_is_the_one_runs_always_had() -> None:
    assert run_id(LINEAGE) == "d82bd24cae90fd0a"
    assert run_id(_with({"shape": SHAPE_MODEL})) == "1dbb1a3ebf6357dc"
    assert run_id(_with({"smooth": {"kind": "lag", "lag": 3}})) == "264f8a14d01b8942"
    assert run_id(_with({"priors": None})) == "43ad88cb580432fb"


@pytest.mark.parametrize("change", [
    {"tracker": "lm"}, {"settings": {"n_particles": 49, "a": [1, 2.5]}}, {"seed": 4},
    {"occlusion": {"spec": "drop=0.5", "drop": 0.5}}, {"frames": [0, 99]},
    {"input": {**LINEAGE["input"], "sha256": "ac" * 32}}, {"priors": {"path": "p.npz", "sha256": "ce" * 32}},
    {"priors": None}, {"shape": SHAPE_MODEL}, {"smooth": {"kind": "interval", "lag": 0}},
], ids=lambda change: next(iter(change)))
def test_every_identity_field_changes_the_run_id(change: dict[str, Any]) -> None:
    assert run_id(_with(change)) != run_id(LINEAGE)


def test_a_changed_shape_model_changes_the_run_id() -> None:
    other = copy.deepcopy(SHAPE_MODEL)
    other["model"]["sha256"] = "ff" * 32
    assert run_id(_with({"shape": other})) != run_id(_with({"shape": SHAPE_MODEL}))


@pytest.mark.parametrize("change", [
    {"input": {**LINEAGE["input"], "path": "y.mcap", "resolved_path": "/elsewhere/y.mcap",
               "dataset": {"root": "/d", "version": "1" * 40}}},
    {"priors": {"path": "elsewhere/p.npz", "sha256": "cd" * 32}},
    {"code_version": {"handreplay": "v2", "git_commit": "0" * 40, "git_dirty": True}},
    {"timings": False}, {"format_version": 2},
    {"shape": {"source": "recording", "recording_shape": "ground-truth", "model": None, "hand_length_m": None}},
], ids=lambda change: next(iter(change)))
def test_paths_code_version_and_timings_leave_the_run_id_alone(change: dict[str, Any]) -> None:
    assert run_id(_with(change)) == run_id(LINEAGE)

