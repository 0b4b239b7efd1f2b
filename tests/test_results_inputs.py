"""docs/RESULTS.md's inputs are reproducible (issue 27 item 8): a fresh import at this checkout, through the
experiments' own import functions, gives the recordings whose sha256 the report lists.

The experiments cache an import only together with the digest of the code that wrote it
(``experiment_data.code_digest``), so a regenerated report lists what this code writes; this test checks
the other half, that the listed digests are this code's. It fails when an importer's output changes and
docs/RESULTS.md was not regenerated. Skipped without the real data sets (``$HANDREPLAY_DATA``).
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import pytest

from handreplay.common.hashing import sha256_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
import experiment_data  # noqa: E402 - from the folder just put on the path
from experiment_grid import load_config  # noqa: E402

DATA = Path(os.environ.get("HANDREPLAY_DATA") or experiment_data.DEFAULT_DATA)
CONFIG = load_config(ROOT / "experiments" / "results.toml")


def noise_px(experiment: str) -> float:
    """The experiment's ``noise_px``, as experiments/results.toml gives it to the import."""
    return float(experiment_data.spec_named(CONFIG, experiment).get("noise_px", 0))


def listed(experiment: str) -> dict[str, str]:
    """Recording name -> the first 16 hex digits of its sha256, as docs/RESULTS.md's Versions list them."""
    text = (ROOT / "docs" / "RESULTS.md").read_text()
    return {m[1]: m[2] for m in re.finditer(rf"^  - {experiment}: `([^`]+\.mcap)` ([0-9a-f]{{16}})$", text, re.M)}


@pytest.mark.skipif(not (DATA / "stb-counting").is_dir(), reason="the STB data set is not here")
def test_a_fresh_stb_import_gives_the_recording_results_md_lists(tmp_path: Path) -> None:
    out = tmp_path / "stb.mcap"
    experiment_data._import_stb(DATA / "stb-counting", out, noise_px=noise_px("stb"))
    assert sha256_file(out)[:16] == listed("stb")["stb.mcap"]


@pytest.mark.skipif(not (DATA / "dexycb-grasps").is_dir(), reason="the DexYCB data set is not here")
def test_a_fresh_dexycb_import_gives_the_recordings_results_md_lists(tmp_path: Path) -> None:
    # One (subject, object) pair of the test subjects: 5 of the 75 recordings, a few seconds.
    experiment_data._import_joints(DATA / "dexycb-grasps", tmp_path, subjects="8", objects="002_master_chef_can",
                                   noise_px=noise_px("dexycb"), jobs=1, log=lambda line: None)
    fresh = {p.name: sha256_file(p)[:16] for p in sorted(tmp_path.glob("*.mcap"))}
    stated = listed("dexycb")
    assert len(fresh) == 5 and {name: stated.get(name) for name in fresh} == fresh
