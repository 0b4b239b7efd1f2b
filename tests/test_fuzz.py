"""Hostile input: a fixed, seeded slice of ``benchmarks/fuzz.py`` (damaged and crafted recordings,
runs and priors fed to every reader and command: clean errors only, no hangs, no half-written outputs)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

_SPEC = importlib.util.spec_from_file_location("handreplay_fuzz",
                                               Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz.py")
assert _SPEC is not None and _SPEC.loader is not None
fuzz = importlib.util.module_from_spec(_SPEC)
sys.modules[_SPEC.name] = fuzz  # its dataclasses look their module up there
_SPEC.loader.exec_module(fuzz)


IN_PROCESS = ("random damage", "crafted values", "declared sizes", "schema content", "forged manifests",
              "non-regular files")
"""The classes that run in this process; disks, races and signals run as subprocesses in test_hostile.py."""


@pytest.mark.slow
def test_crafted_and_damaged_inputs_give_clean_errors(tmp_path: Path) -> None:
    tally = fuzz.fuzz(tmp_path, cases=50, seed=7, heavy_every=25, classes=IN_PROCESS, class_cases=4)
    assert not tally.failures, "\n".join(tally.failures[:5])
    assert tally.cases >= 100 and tally.clean_errors > 0 and tally.recoveries > 0
    for name in IN_PROCESS:  # every class ran, and its counts add up
        counts = tally.per_class[name]
        assert counts.cases > 0 and counts.calls == counts.ok + counts.clean_errors + counts.failures, name
    assert tally.per_class["schema content"].ok < tally.per_class["schema content"].calls  # refusals happened
    assert sum(c.cases for c in tally.per_class.values()) == tally.cases


def test_mutations_are_deterministic() -> None:
    import numpy as np

    data, other = bytes(range(256)) * 40, b"x" * 3000
    a = [fuzz.mutate(data, rng, [other]) for rng in [np.random.default_rng(3)] for _ in range(20)]
    b = [fuzz.mutate(data, rng, [other]) for rng in [np.random.default_rng(3)] for _ in range(20)]
    assert a == b and len({what.split()[0] for what, _ in a}) > 3


def test_loading_priors_never_unpickles(tmp_path: Path) -> None:
    import numpy as np

    from handreplay.common.errors import InputError
    from handreplay.formats.priors_file import load_priors

    path = tmp_path / "evil.npz"
    fuzz._npz(path, {"metadata": np.array([{"exec": "code"}], dtype=object)}, allow_pickle=True)
    with pytest.raises(InputError):
        load_priors(path)


@pytest.mark.slow
def test_the_cli_audit_finds_no_traceback_hang_or_silent_result(tmp_path: Path) -> None:
    """``benchmarks/audit_cli.py`` (issue 23's re-audit: importer JSON, shape models, crafted run estimates,
    hostile command-line values) over every class: each call a clean refusal or a meaningful success."""
    spec = importlib.util.spec_from_file_location("handreplay_audit_cli",
                                                  Path(__file__).resolve().parents[1] / "benchmarks" / "audit_cli.py")
    assert spec is not None and spec.loader is not None
    audit = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(audit)
    counts, failures = audit.audit(tmp_path)
    assert not failures, "\n".join(failures[:5])
    for name in audit.CLASSES:
        assert counts[name, "refused"] > 0, name
    assert sum(counts.values()) >= 150
