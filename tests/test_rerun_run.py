"""The run view a person reads (issue 27, item 6): what the camera, 3D, posterior, evidence, latent and error
views hold, read back from the .rrd (``support.rrd_columns``), and the blueprint that lays them out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rerun.blueprint as rrb
from support import rrd_columns

from handreplay.formats.recording_io import read_recording
from handreplay.formats.run_file import read_run
from handreplay.replay import colors
from handreplay.replay.cli import main as replay_main
from handreplay.replay.colors import model_colors
from handreplay.replay.rerun_run import (
    DRAW_ORDER,
    EVIDENCE_RANGE,
    EVIDENCE_SPAN,
    EVIDENCE_WINDOW,
    HIDDEN_HEIGHT,
    LABEL_GAP,
    LABEL_HEIGHT,
    POSTERIOR_HEIGHT,
    RING_RADIUS_PX,
    UNTRACKED,
    legend_markdown,
    posterior_picture,
    run_blueprint,
    windowed_mean,
)
from handreplay.tracking.metrics import joint_errors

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


def test_frames_not_tracked_are_dark_and_hidden_frames_make_a_strip() -> None:
    names = ("free", "grasp", "tripod")
    # A video's frames before the hand: no posterior; they showed as the last model (tripod) before.
    posterior = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    picture = posterior_picture(posterior, None, names, hidden=np.array([False, True, True]))
    assert picture.shape == (POSTERIOR_HEIGHT + LABEL_GAP + HIDDEN_HEIGHT, 3, 3)
    assert (picture[:POSTERIOR_HEIGHT, :2] == UNTRACKED).all() and (picture[:POSTERIOR_HEIGHT, 2] == model_colors(0)).all()
    strip = picture[-HIDDEN_HEIGHT:]
    assert (strip[:, 1:] == colors.HIDDEN).all() and not (strip[:, 0] == colors.HIDDEN).all(axis=-1).any()


def test_the_colours_that_share_a_view_are_far_apart() -> None:
    def distance(a: object, b: object) -> float:
        return float(np.linalg.norm(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)))

    palette = model_colors(np.arange(21))
    # The smoothed estimate beside the particles (3D) and the estimate and ground truth; the rings beside all of them.
    # (the nearest to white is light pink, the 15th action's; purple, the 4th's, was 90 from the old magenta)
    for mark in (colors.SMOOTHED, colors.HIDDEN):
        assert min(distance(mark, c) for c in [*palette, colors.ESTIMATE, colors.TRUTH]) > 75, mark
    assert min(distance(colors.SMOOTHED, c) for c in palette[:6]) > 120  # free and the first five actions
    assert distance(colors.SMOOTHED, colors.HIDDEN) > 90
    # replay diff: run B beside run A and the ground truth (it was orange, next to gold)
    assert min(distance(colors.RUN_B, c) for c in (colors.RUN_A, colors.TRUTH, colors.ESTIMATE)) > 150


def test_windowed_mean_carries_the_previous_block() -> None:
    values = np.arange(10, dtype=float)[:, None]
    whole = windowed_mean(values, np.zeros((0, 1)), window=3).mean[:, 0]
    assert np.allclose(whole, [0, 0.5, 1, 2, 3, 4, 5, 6, 7, 8])
    first = windowed_mean(values[:4], np.zeros((0, 1)), window=3)
    second = windowed_mean(values[4:], first.raw[-2:], window=3)
    assert np.allclose(np.concatenate([first.mean, second.mean])[:, 0], whole)


def _views(item: object) -> list:
    if isinstance(item, rrb.Container):
        return [v for c in item.contents for v in _views(c)]
    return [item]


def test_the_blueprint_puts_the_active_action_first_and_the_eye_on_the_hand() -> None:
    blueprint = run_blueprint(("free", "grasp", "pinch"), True)
    tabs = [c for c in _containers(blueprint.root_container) if c.name == "latent coordinates"]
    assert len(tabs) == 1 and tabs[0].active_tab == 0
    assert [v.origin for v in tabs[0].contents] == ["active_latent", "latent/grasp", "latent/pinch"]
    views = {v.name: v for v in _views(blueprint.root_container)}
    (evidence,) = [v for name, v in views.items() if name.startswith("log-evidence")]
    assert f"mean of {EVIDENCE_WINDOW} frames" in evidence.name and f"±{EVIDENCE_SPAN} frames" in evidence.name
    # The frames round the current one (a whole run's evidence is a wall of crossings), on the frame timeline.
    ranges = repr(evidence.properties["VisibleTimeRanges"])
    assert f"'end': {EVIDENCE_SPAN}, 'start': -{EVIDENCE_SPAN}" in ranges and "'timeline': 'frame'" in ranges
    assert views["error against ground truth"].origin == "error"  # the smoothed error series join the filtered ones
    eye = views["3D"].properties["EyeControls3D"]
    assert "world/tracker/joints" in repr(eye) and "0.34" in repr(eye)  # 23 cm from the hand it follows


def _containers(item: object) -> list:
    if not isinstance(item, rrb.Container):
        return []
    return [item] + [c for child in item.contents for c in _containers(child)]


@pytest.fixture(scope="module")
def lm_smooth(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An lm run with --smooth and a hidden index finger (frames 60-69), and its Rerun log."""
    folder = tmp_path_factory.mktemp("lm_smooth")
    out, rrd = folder / "r.run.mcap", folder / "r.rrd"
    assert replay_main(["run", str(DEMO), "--tracker", "lm", "--smooth", "--occlude", "finger=index@60-70",
                        "--frames", "55:100", "--no-timings", "--out", str(out), "--rrd", str(rrd)]) == 0
    return out, rrd


def test_the_camera_view_draws_each_skeleton_its_own_way(lm_smooth: tuple[Path, Path]) -> None:
    out, rrd = lm_smooth
    cols, run = rrd_columns(rrd), read_run(out)
    # The observed keypoints are dots: their class carries no bones in the camera (the estimate draws the hand).
    ((context,),) = cols["/world/camera/keypoints (static)"]["AnnotationContext:context"]  # one row, one instance
    assert len(context) == 6 and all(not c["class_description"]["keypoint_connections"] for c in context)
    # The ground truth is a wide band under the estimate's thin bones, the smoothed one a narrower band between.
    truth, smoothed = cols["/world/camera/ground_truth"], cols["/world/camera/smoothed"]
    assert min(r for row in truth["LineStrips2D:radii"] for r in row) > max(
        r for row in smoothed["LineStrips2D:radii"] for r in row)
    order = {name: cols[f"/world/camera/{name} (static)"][next(k for k in cols[f"/world/camera/{name} (static)"]
                                                                if k.endswith("draw_order"))][0][0]
             for name in DRAW_ORDER}
    assert order["ground_truth"] < order["smoothed"] < order["keypoints"] < order["estimate"] < order["occluded"]
    # Rings of RING_RADIUS_PX round every keypoint the occlusion hid, on the frames it hid them (index: 5-8).
    rings = cols["/world/camera/occluded"]
    recording = read_recording(DEMO)
    for frame, strips in zip(rings["frame"], rings["LineStrips2D:strips"], strict=True):
        seen = recording.keypoints[frame, 5:9, 2] > 0 if 60 <= frame < 70 else np.zeros(4, dtype=bool)
        assert len(strips) == int(seen.sum()), frame
        for strip, (u, v) in zip(strips, recording.keypoints[frame, 5:9, :2][seen], strict=True):
            assert np.allclose(np.linalg.norm(np.asarray(strip) - [u, v], axis=1), RING_RADIUS_PX, atol=1e-3)
    assert set(run.frames[np.asarray(run.hidden).any(axis=1)]) == set(range(60, 70))


def test_the_smoothed_error_is_beside_the_filtered_one(lm_smooth: tuple[Path, Path]) -> None:
    out, rrd = lm_smooth
    cols, run = rrd_columns(rrd), read_run(out)
    assert run.smoothed is not None
    truth = read_recording(DEMO).joints
    assert truth is not None
    logged = cols["/error/smoothed_mm"]
    assert logged["frame"] == run.frames.tolist()
    expected = 1000.0 * joint_errors(run.smoothed.joints, truth[run.frames]).mean(axis=1)
    assert np.allclose([v[0] for v in logged["Scalars:scalars"]], expected, atol=1e-4)
    assert "/error/smoothed_wrist_aligned_mm" in cols and "/error/wrist_aligned_mm" in cols


def test_view_of_a_smoothed_run_file_draws_the_smoothed_estimate_again(lm_smooth: tuple[Path, Path],
                                                                     tmp_path: Path) -> None:
    out, rrd = lm_smooth
    again = tmp_path / "again.rrd"
    assert replay_main(["view", str(out), "--out", str(again)]) == 0
    first, second = rrd_columns(rrd), rrd_columns(again)
    for entity in ("/world/camera/smoothed", "/world/smoothed/joints", "/error/smoothed_mm"):
        assert second[entity]["frame"] == first[entity]["frame"]
        for name, values in first[entity].items():
            assert np.allclose(np.asarray(second[entity][name], dtype=float), np.asarray(values, dtype=float),
                               atol=1e-4), (entity, name)


@pytest.mark.parametrize("tracker", ["pf", "lm"])
def test_evidence_is_a_windowed_mean_relative_to_the_best_and_a_tab_follows_the_active_action(
        tmp_path: Path, tracker: str) -> None:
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
    # Each model's log-evidence minus the best's, floored at the plot's bottom, averaged over the last frames.
    relative = np.maximum(np.nan_to_num(run.log_evidence - np.nanmax(run.log_evidence, axis=1, keepdims=True),
                                        nan=EVIDENCE_RANGE[0]), EVIDENCE_RANGE[0])
    expected = np.stack([relative[max(0, t - EVIDENCE_WINDOW + 1):t + 1].mean(axis=0) for t in range(len(relative))])
    assert np.allclose(evidence, expected, atol=1e-6)
    latents = {e for e in cols if e.startswith("/latent/") and not e.endswith("(static)")}
    assert latents and all(e.split("/")[2] in run.model_names[1:] for e in latents)
    if tracker == "lm":  # each action's fit every frame after the start
        assert {e.split("/")[2] for e in latents} == set(run.model_names[1:])
    # active_latent: the latent of the action the decision is in, nothing on free frames
    active = cols["/active_latent/a1"]
    model = dict(zip(run.frames.tolist(), run.decisions, strict=True))
    assert active["frame"] and all(model[f] != "free" for f in active["frame"])
    for frame, value in zip(active["frame"], active["Scalars:scalars"], strict=True):
        own = cols[f"/latent/{model[frame]}/a1"]
        assert np.isclose(own["Scalars:scalars"][own["frame"].index(frame)][0], value[0])


def test_legend_names_every_model_with_its_colour() -> None:
    text = legend_markdown(("free", "power_cylinder", "tripod"), has_truth=True, particles=True)
    assert "grey `free`" in text and "orange `power_cylinder`" in text and "green `tripod`" in text
    assert "gold" in text and "heaviest particles" in text


