"""What a pf run file keeps of its particle clouds: by default the heaviest particles, the whole cloud on request."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from support import rrd_columns

from handreplay.formats.run_file import iter_run_frames
from handreplay.replay.cli import main as replay_main
from handreplay.replay.pipeline import KEPT_PARTICLES, KEPT_PER_MODEL

DEMO = Path(__file__).resolve().parents[1] / "recordings" / "demo.mcap"
# Frames 270-290 hold the start of a lateral_key execution: action particles enter.
ARGS = ["--tracker", "pf", "--particles", "150", "--frames", "270:290", "--seed", "3", "--no-timings"]


def test_default_runs_keep_the_heaviest_particles_and_view_logs_the_same(tmp_path: Path) -> None:
    run, rrd, full = tmp_path / "pf.run.mcap", tmp_path / "pf.rrd", tmp_path / "full.run.mcap"
    assert replay_main(["run", str(DEMO), *ARGS, "--out", str(run), "--rrd", str(rrd)]) == 0
    assert replay_main(["run", str(DEMO), *ARGS, "--out", str(full), "--no-rrd", "--full-particles"]) == 0
    kept, whole = list(iter_run_frames(run)), list(iter_run_frames(full))
    assert len(kept) == len(whole) == 20
    for a, b in zip(kept, whole):
        ca, cb = a.estimate.particles, b.estimate.particles
        assert cb.indices is None and len(cb.weights) == 150 and cb.size == 150
        assert len(ca.weights) == KEPT_PARTICLES and ca.size == 150
        # The kept rows are the whole cloud's rows, at the file's precision (float32).
        np.testing.assert_array_equal(ca.poses, cb.poses[ca.indices])
        np.testing.assert_array_equal(ca.weights, cb.weights[ca.indices])
        np.testing.assert_array_equal(ca.model_ids, cb.model_ids[ca.indices])
        assert ca.weights.max() == cb.weights.max()
        counts = np.bincount(cb.model_ids, minlength=len(ca.model_count))
        np.testing.assert_array_equal(ca.model_count, counts)
        np.testing.assert_allclose(ca.model_mass, np.bincount(cb.model_ids, weights=cb.weights, minlength=len(counts)),
                                   atol=1e-6)
        kept_counts = np.bincount(ca.model_ids, minlength=len(counts))
        assert np.all(kept_counts[counts > 0] >= np.minimum(KEPT_PER_MODEL, counts[counts > 0]))
    assert any(len(set(f.estimate.particles.model_ids.tolist())) > 1 for f in kept)
    assert run.stat().st_size < full.stat().st_size / 1.8
    # replay view of the run file logs what the run logged.
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(run), "--out", str(again)]) == 0
    assert rrd_columns(again) == rrd_columns(rrd)
