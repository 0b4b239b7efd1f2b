"""The run blueprint's own pictures and series: stacked posterior, relative evidence, legend."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support import rrd_columns

from handreplay.formats.run_file import read_run
from handreplay.replay.cli import main as replay_main
from handreplay.replay.colors import model_colors
from handreplay.replay.rerun_run import LABEL_GAP, LABEL_HEIGHT, POSTERIOR_HEIGHT, legend_markdown, posterior_picture

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "recordings" / "demo.mcap"


def test_posterior_picture_stacks_the_shares_bottom_up_over_the_label_band() -> None:
    names = ("free", "grasp", "pinch")
    picture = posterior_picture(np.array([[0.25, 0.75, 0.0], [0.0, 0.5, 0.5]]), ["free", "pinch"], names)
    assert picture.shape == (POSTERIOR_HEIGHT + LABEL_GAP + LABEL_HEIGHT, 2, 3) and picture.dtype == np.uint8
    area = picture[:POSTERIOR_HEIGHT]
    # Column 0: free fills the bottom quarter, grasp the rest; column 1: grasp the bottom half, pinch the top.
    assert (area[-25:, 0] == model_colors(0)).all() and (area[:-25, 0] == model_colors(1)).all()
    assert (area[-50:, 1] == model_colors(1)).all() and (area[:50, 1] == model_colors(2)).all()
    band = picture[-LABEL_HEIGHT:]
    assert (band[:, 0] == model_colors(0)).all() and (band[:, 1] == model_colors(2)).all()
    assert posterior_picture(np.array([[1.0, 0.0, 0.0]]), None, names).shape == (POSTERIOR_HEIGHT, 1, 3)


def test_legend_names_every_model_with_its_colour() -> None:
    text = legend_markdown(("free", "power_cylinder", "tripod"), has_truth=True, particles=True)
    assert "grey `free`" in text and "orange `power_cylinder`" in text and "green `tripod`" in text
    assert "gold" in text and "heaviest particles" in text


@pytest.mark.parametrize("tracker", ["pf", "lm"])
def test_evidence_is_relative_to_the_best_model_and_latents_are_per_action(tmp_path: Path, tracker: str) -> None:
    out, rrd = tmp_path / "r.run.mcap", tmp_path / "r.rrd"
    extra = ["--particles", "64"] if tracker == "pf" else []
    assert replay_main(["run", str(DEMO), "--tracker", tracker, *extra, "--frames", "55:100", "--no-timings",
                        "--out", str(out), "--rrd", str(rrd)]) == 0
    run, cols = read_run(out), rrd_columns(rrd)
    evidence = np.full((len(run.frames), len(run.model_names)), np.nan)
    for k, name in enumerate(run.model_names):
        entity = cols[f"/evidence/{name}"]
        rows = np.searchsorted(run.frames, entity["frame"])
        evidence[rows, k] = [v[0] for v in entity["Scalars:scalars"]]
    assert np.allclose(np.nanmax(evidence, axis=1), 0.0)
    expected = run.log_evidence - run.log_evidence.max(axis=1, keepdims=True)
    assert np.allclose(evidence[np.isfinite(expected)], expected[np.isfinite(expected)], atol=1e-6)
    latents = {e for e in cols if e.startswith("/latent/") and not e.endswith("(static)")}
    assert latents and all(e.split("/")[2] in run.model_names[1:] for e in latents)
    if tracker == "lm":  # each action's fit every frame after the start
        assert {e.split("/")[2] for e in latents} == set(run.model_names[1:])
