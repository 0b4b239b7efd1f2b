"""`replay run --corrupt`: runs on the keypoints a detector might have reported (tracking/corruption.py)."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from support import DEMO, FakeTracker, one_line_error, rrd_columns

from handreplay.formats.recording_io import Frame
from handreplay.formats.run_file import read_run
from handreplay.replay import pipeline
from handreplay.replay.cli import main as replay_main
from handreplay.replay.evaluate import TABLE_COLUMNS, table_columns
from handreplay.replay.pipeline import RunSpec, prepare
from handreplay.replay.run_lineage import identity
from handreplay.replay.runner import frame_result
from handreplay.replay.sweep import grid
from handreplay.tracking.camera import Camera
from handreplay.tracking.corruption import parse_corruption
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.tracker import Observation

SPEC = "outliers=0.1:30-80,swap=0.2,jitter=2:5,misses=0.05:3"


def _run(tmp: Path, name: str, *extra: str, frames: str = "300:360", tracker: str = "lm-free") -> Path:
    out = tmp / f"{name}.run.mcap"
    argv = ["run", str(DEMO), "--tracker", tracker, "--frames", frames, "--out", str(out), "--no-rrd",
            "--no-timings", *extra]
    assert replay_main(argv) == 0
    return out


def test_a_corrupted_run_is_deterministic_differs_from_the_clean_run_and_records_its_spec(tmp_path: Path) -> None:
    clean = _run(tmp_path, "clean")
    a = _run(tmp_path, "a", "--corrupt", SPEC)
    b = _run(tmp_path, "b", "--corrupt", SPEC)
    assert a.read_bytes() == b.read_bytes()
    run, plain = read_run(a), read_run(clean)
    assert not np.array_equal(run.poses, plain.poses)
    assert run.lineage["corruption"] == parse_corruption(SPEC).to_dict()
    assert "corruption" not in plain.lineage and "corruption" not in identity(plain.lineage)
    assert run.lineage["run_id"] != plain.lineage["run_id"]
    # another seed draws another corruption: another run
    other = read_run(_run(tmp_path, "c", "--corrupt", SPEC, "--seed", "1"))
    assert other.lineage["run_id"] != run.lineage["run_id"] and not np.array_equal(other.poses, run.poses)


def test_view_of_a_corrupted_run_is_the_log_replay_run_wrote(tmp_path: Path) -> None:
    out, rrd = tmp_path / "c.run.mcap", tmp_path / "c.rrd"
    assert replay_main(["run", str(DEMO), "--tracker", "lm-free", "--frames", "300:330", "--no-timings",
                        "--corrupt", SPEC, "--out", str(out), "--rrd", str(rrd)]) == 0
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(out), "--out", str(again)]) == 0
    assert rrd_columns(again) == rrd_columns(rrd)  # the keypoints the tracker saw, drawn again


def test_an_empty_spec_is_the_clean_run() -> None:
    ids = set()
    for corruption in ("none", "", "swap=0", "outliers=0:30-80"):
        with prepare(RunSpec(DEMO, "lm-free", frames="0:50", rerun="none", corruption=corruption,
                             out=Path("unused.run.mcap"))) as prepared:
            assert prepared.corrupted is None and "corruption" not in prepared.lineage
            ids.add(prepared.run_id)
    assert len(ids) == 1


class _Spy(FakeTracker):
    """The fake tracker, keeping every observation it gets as (21, 3)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.frames: list[np.ndarray] = []

    def start(self, observation: Observation) -> object:
        self.frames.append(np.column_stack([observation.keypoints, observation.confidence]))
        return super().start(observation)

    def step(self, observation: Observation) -> object:
        self.frames.append(np.column_stack([observation.keypoints, observation.confidence]))
        return super().step(observation)


def _spy_on_trackers(monkeypatch: pytest.MonkeyPatch, spy: type[_Spy] = _Spy) -> list[_Spy]:
    """Runs get a ``spy`` tracker; the list returned fills with every one made."""
    made: list[_Spy] = []

    def make(name: str, camera: Camera, shape: HandShape, models: Mapping[str, object] | None,
             rng: np.random.Generator, **_: object) -> _Spy:
        made.append(spy(camera, shape, models, rng, name=name))
        return made[-1]

    monkeypatch.setattr(pipeline, "make_tracker", make)
    return made


def _observations(monkeypatch: pytest.MonkeyPatch, tmp: Path, frames: str, corruption: str) -> list[np.ndarray]:
    made = _spy_on_trackers(monkeypatch)
    pipeline.run(RunSpec(DEMO, "lm-free", frames=frames, rerun="none", corruption=corruption, foxglove=False,
                         out=tmp / f"{frames.replace(':', '-')}.run.mcap", timings=False, recovery=False,
                         outliers=False,
                         force=True))
    return made[-1].frames


def test_a_frame_range_sees_the_corrupted_keypoints_of_the_full_run(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path) -> None:
    spec = "outliers=0.2:30-80,jitter=3:5"  # no misses: every frame is tracked, so frame i is observation i
    full = _observations(monkeypatch, tmp_path, "0:120", spec)
    part = _observations(monkeypatch, tmp_path, "80:120", spec)
    assert len(full) == 120 and len(part) == 40
    np.testing.assert_array_equal(np.array(part), np.array(full[80:]))
    clean = _observations(monkeypatch, tmp_path, "80:120", "none")
    assert not np.array_equal(np.array(clean), np.array(part))
    # the occlusion hides keypoints on top of the corruption: the visible ones are the corrupted ones
    with prepare(RunSpec(DEMO, "lm-free", rerun="none", corruption=spec, out=tmp_path / "x.run.mcap")) as prepared:
        corrupted = prepared.corrupted
        assert corrupted is not None and prepared.clean_keypoints is not None
        assert corrupted.dtype == prepared.clean_keypoints.dtype
    seen = corrupted[80:120, :, 2] > 0
    np.testing.assert_allclose(np.array(part)[:, :, :2][seen], corrupted[80:120, :, :2][seen].astype(float))


def test_the_2d_error_without_joints_is_against_the_clean_keypoints(fake: None) -> None:
    with prepare(RunSpec(DEMO, "lm-free", rerun="none", frames="0:20", corruption="outliers=1:50-50",
                         out=Path("unused.run.mcap"))) as prepared:
        clean, corrupted = prepared.clean_keypoints, prepared.corrupted
        camera = prepared.reader.camera
        assert clean is not None and corrupted is not None
        estimate = prepared.tracker.start(Observation.from_array(clean[0]))
    frame = Frame(0, 0, corrupted[0])  # no joints: the 2D error is the only one
    against_clean = frame_result(frame, estimate, np.zeros(21, bool), np.zeros(21, bool), 0.0, camera.project,
                                 clean[0]).pixel_error
    against_frame = frame_result(frame, estimate, np.zeros(21, bool), np.zeros(21, bool), 0.0,
                                 camera.project).pixel_error
    visible = clean[0, :, 2] > 0
    expected = float(np.linalg.norm(estimate.keypoints[visible] - clean[0, visible, :2], axis=1).mean())
    assert against_clean == pytest.approx(expected) and against_frame != pytest.approx(expected)


def test_a_bad_spec_is_one_line_and_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x.run.mcap"
    assert replay_main(["run", str(DEMO), "--corrupt", "garbage", "--out", str(out), "--no-rrd"]) == 2
    assert "--corrupt" in one_line_error(capsys) and not out.exists()
    assert replay_main(["sweep", str(DEMO), "--corrupt", "outliers=2:30-80", "--out", str(tmp_path / "s")]) == 2
    assert "corruption" in one_line_error(capsys)


def test_grid_nests_corruptions_inside_occlusions_and_keeps_the_default_order() -> None:
    recordings = [DEMO]
    plain = grid(recordings, ["lm-free", "pf-free"], ["none", "drop=0.4"], [0, 1])
    assert [j.spec for j in plain] == [j.spec for j in grid(recordings, ["lm-free", "pf-free"], ["none", "drop=0.4"],
                                                            [0, 1], corruptions=["none"])]
    assert all(j.spec.corruption == "none" for j in plain)
    jobs = grid(recordings, ["lm-free"], ["none", "drop=0.4"], [0, 1], corruptions=["none", "swap=0.1"])
    assert [(j.spec.occlusion, j.spec.corruption, j.spec.seed) for j in jobs] == [
        (o, c, s) for o in ("none", "drop=0.4") for c in ("none", "swap=0.1") for s in (0, 1)]


def test_a_sweep_over_two_corruptions_tables_both(tmp_path: Path, fake: None) -> None:
    base = ["sweep", str(DEMO), "--trackers", "lm-free", "--occlude", "none", "--frames", "0:40", "--no-timings"]
    assert replay_main([*base, "--corrupt", "none", "--corrupt", "outliers=0.1:30-80", "--out", str(tmp_path / "a")]) == 0
    summary = (tmp_path / "a" / "summary.md").read_text().splitlines()
    assert "| corruption |" in summary[0]
    assert sum("| none | none |" in line for line in summary) == 1
    assert sum("| none | outliers=0.1:30-80:0.9-1 |" in line for line in summary) == 1
    runs = list(csv.DictReader(io.StringIO((tmp_path / "a" / "runs.csv").read_text())))
    assert sorted(r["corruption"] for r in runs) == ["none", "outliers=0.1:30-80:0.9-1"]
    # a sweep without corruptions keeps the tables it had: no corruption column anywhere
    assert replay_main([*base, "--out", str(tmp_path / "b")]) == 0
    for name in ("summary.md", "summary.csv", "runs.csv"):
        assert "corruption" not in (tmp_path / "b" / name).read_text()
    assert table_columns([{"tracker": "lm", "occlusion": "none"}]) == TABLE_COLUMNS


def test_experiment_files_take_corruptions_at_the_top_and_per_experiment(tmp_path: Path) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    from experiment_grid import Experiment, experiment_jobs, load_config

    path = tmp_path / "x.toml"
    path.write_text('trackers = ["lm-free"]\n[[experiment]]\nname = "a"\n[[experiment]]\nname = "b"\n'
                    'corruptions = ["none", "misses=0.1:4"]\n')
    config = load_config(path)
    assert config["corruptions"] == ["none"]
    a, b = (Experiment(e["name"], e["name"], "", [DEMO], None, None, None, e) for e in config["experiment"])
    assert {j.spec.corruption for j in experiment_jobs(a, config)} == {"none"}
    assert [j.spec.corruption for j in experiment_jobs(b, config)] == ["none", "misses=0.1:4"]
    path.write_text('corruptions = "none"\n[[experiment]]\nname = "a"\n')
    with pytest.raises(Exception, match="corruptions must be"):
        load_config(path)


class _ViewsSpy(_Spy):
    """``_Spy`` that also keeps every further view the tracker fuses, as (n_views, 21, 3)."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)
        self.views: list[np.ndarray] = []

    def _keep(self, observation: Observation) -> None:
        self.views.append(np.array([np.column_stack([v.keypoints, v.confidence]) for v in observation.views]))

    def start(self, observation: Observation) -> object:
        self._keep(observation)
        return super().start(observation)

    def step(self, observation: Observation) -> object:
        self._keep(observation)
        return super().step(observation)


def test_every_fused_camera_gets_its_own_detector_errors(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Issue 24: ``--corrupt`` with ``--cameras 2`` errs in camera 1 too, from camera 1's own stream; camera 0's
    errors are those of a camera-0-only run of the same recording."""
    from handreplay.formats.recording_reader import RecordingReader
    from handreplay.recorder.cli import main as recorder_main

    recording = tmp_path / "two.mcap"
    assert recorder_main(["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4", "--cameras", "2",
                          "--out", str(recording)]) == 0
    spec = "outliers=0.3:30-80"

    def prepared(cameras: int) -> tuple[np.ndarray, list[np.ndarray]]:
        with prepare(RunSpec(recording, "lm-free", rerun="none", corruption=spec, cameras=cameras,
                             out=tmp_path / "x.run.mcap")) as p:
            assert p.corrupted is not None
            return p.corrupted, p.corrupted_views

    one, none = prepared(1)
    zero, views = prepared(2)
    np.testing.assert_array_equal(zero, one)
    assert none == [] and len(views) == 1
    with RecordingReader(recording) as reader:
        clean0, clean1 = np.stack(list(reader.keypoints())), reader.view_keypoints()[0]
    moved0 = np.any(zero[..., :2] != clean0[..., :2], axis=-1)
    moved1 = np.any(views[0][..., :2] != clean1[..., :2], axis=-1)
    assert 0.2 < moved1.mean() < 0.4 and not np.array_equal(moved0, moved1)  # its own draws, at the spec's rate
    np.testing.assert_array_equal(views[0][~moved1], clean1[~moved1])

    made = _spy_on_trackers(monkeypatch, _ViewsSpy)
    pipeline.run(RunSpec(recording, "lm-free", rerun="none", corruption=spec, cameras=2, foxglove=False,
                         out=tmp_path / "run.mcap", timings=False, recovery=False, outliers=False, force=True))
    spy = made[-1]
    assert isinstance(spy, _ViewsSpy)
    seen = np.array(spy.views)[:, 0]  # camera 1 as the tracker got it, frame by frame from the first
    first = len(clean1) - len(seen)
    visible = seen[..., 2] > 0
    np.testing.assert_allclose(seen[..., :2][visible], views[0][first:, :, :2][visible].astype(float))


def test_view_of_a_corrupted_two_camera_run_is_the_log_replay_run_wrote(tmp_path: Path) -> None:
    from handreplay.recorder.cli import main as recorder_main

    recording, out, rrd, again = (tmp_path / n for n in ("two.mcap", "c.run.mcap", "c.rrd", "again.rrd"))
    assert recorder_main(["synth", "--actions", "tripod", "--free-frames", "5,8", "--seed", "4", "--cameras", "2",
                          "--out", str(recording)]) == 0
    assert replay_main(["run", str(recording), "--tracker", "lm-free", "--cameras", "2", "--no-timings",
                        "--corrupt", "outliers=0.2:30-80", "--out", str(out), "--rrd", str(rrd)]) == 0
    assert replay_main(["view", str(out), "--out", str(again)]) == 0
    assert rrd_columns(again) == rrd_columns(rrd)  # camera 1 too: the keypoints the tracker saw, drawn again
