"""PNG plots show every run given, or say which they leave out and why."""

from __future__ import annotations

from pathlib import Path

from handreplay.replay.cli import main as replay_main
from handreplay.replay.evaluate import evaluate, sequence_runs, write_plots

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp: Path, name: str, recording: Path, *extra: str) -> Path:
    out = tmp / f"{name}.run.mcap"
    assert replay_main(["run", str(recording), "--tracker", "lm-free", "--frames", "0:20", "--no-rrd", "--no-timings",
                        "--out", str(out), *extra]) == 0
    return out


def test_error_over_time_draws_every_run_of_the_recording_and_names_the_rest(tmp_path: Path) -> None:
    demo, other = ROOT / "recordings" / "demo.mcap", ROOT / "recordings" / "train" / "synth-s00.mcap"
    paths = [_run(tmp_path, "a", demo), _run(tmp_path, "b", demo, "--occlude", "drop=0.3", "--seed", "1"),
             _run(tmp_path, "c", other)]
    rows = evaluate(paths)
    chosen, left_out = sequence_runs(rows)
    # Two runs of one tracker under different conditions: both drawn, each label says which it is.
    assert set(chosen) == {"lm-free (none, seed 0)", "lm-free (drop=0.3, seed 1)"}
    assert len(left_out) == 1 and "synth-s00.mcap" in left_out[0] and "another recording" in left_out[0]
    notes: list[str] = []
    written = write_plots(rows, tmp_path, notes=notes)
    assert (tmp_path / "error_over_time.png") in written
    assert notes == [f"error_over_time.png shows 2 of 3 runs; left out: {left_out[0]}"]
