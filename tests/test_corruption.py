"""The detector error model: its grammar, its errors, determinism, and what each term does to keypoints."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handreplay.tracking.corruption import (
    MIDDLE_MCP,
    NEIGHBOURS,
    TERMS,
    WRIST,
    CorruptionSpec,
    Outliers,
    corrupt,
    parse_corruption,
)
from handreplay.tracking.hand_model import FINGER_KEYPOINTS, FINGER_NAMES

DOCS = Path(__file__).resolve().parents[1] / "docs" / "DETECTORS.md"


def _detections(T: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Clean (T, 21, 2) keypoints spread over an image and (T, 21) confidences in [0.3, 0.8]."""
    rng = np.random.default_rng(1000 + seed)
    return rng.uniform(100.0, 500.0, (T, 21, 2)), rng.uniform(0.3, 0.8, (T, 21))


def _apply(text: str, T: int = 500, seed: int = 0, detections: tuple[np.ndarray, np.ndarray] | None = None):
    z, c = detections if detections is not None else _detections(T)
    return corrupt(parse_corruption(text), z, c, np.random.default_rng(seed))


def _runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, lengths) of the runs of True in a 1D bool array."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return starts, ends - starts


# -- the grammar

@pytest.mark.parametrize("text", [
    "none", "outliers=0.05:30-80", "outliers=0.05:30-80:0.5-0.75", "swap=0.1", "swap=0.1:fingers",
    "swap=0.1:tips:index-middle", "swap=0.2:fingers:thumb-little", "flip=0.05", "jitter=3", "jitter=3:10",
    "misses=0.1", "misses=0.1:8", "confidence=shuffle", "confidence=redraw:0.2-1",
    "misses=0.1:8,outliers=0.05:30-80,jitter=2.5:4,swap=0.1,flip=0.02,confidence=shuffle",
])
def test_spec_text_round_trips(text: str) -> None:
    spec = parse_corruption(text)
    assert parse_corruption(str(spec)) == spec
    assert str(parse_corruption(str(spec))) == str(spec)


def test_canonical_text_ignores_order_and_spelling() -> None:
    a = parse_corruption("misses=0.10:8, outliers=5e-2:30-80.0:0.9-1.0, swap=0.1:tips:neighbours")
    b = parse_corruption("swap=0.1,outliers=0.05:30-80,misses=0.1:8")
    assert a == b and str(a) == str(b) == "swap=0.1:tips,outliers=0.05:30-80:0.9-1,misses=0.1:8"


@pytest.mark.parametrize("text", ["", "none", "outliers=0:30-80", "swap=0", "flip=0", "jitter=0:5", "misses=0:4"])
def test_terms_without_effect_are_the_empty_spec(text: str) -> None:
    spec = parse_corruption(text)
    assert spec.empty and spec == CorruptionSpec() and str(spec) == "none"


@pytest.mark.parametrize(("text", "says"), [
    ("wobble=0.1", "unknown corruption term 'wobble'"),
    ("jitter=1,jitter=2", "'jitter' given twice"),
    ("outliers=1.5:30-80", r"fraction in \[0, 1\]"),
    ("outliers=0.1", "':'-separated values"),
    ("outliers=0.1:80-30", "0 <= A <= B <= 10000"),
    ("outliers=0.1:30-1e999", "0 <= A <= B <= 10000"),
    ("outliers=0.1:30-80:0-1", "0 < A <= B <= 1"),
    ("swap=0.1:toes", "tips, fingers"),
    ("swap=0.1:tips:index-pinky", "two different fingers"),
    ("swap=0.1:tips:index-index", "two different fingers"),
    ("flip", "expected flip=R"),
    ("flip=-0.1", "a number >= 0"),
    ("jitter=nan", "a number >= 0"),
    ("misses=0.1:0", "at least 1 frame"),
    ("misses=0.1:2.5", "whole frames"),
    ("confidence=redraw:0-1", "0 < A <= B <= 1"),
    ("confidence=loud", "shuffle or redraw:A-B"),
])
def test_bad_specs_are_refused_in_one_line_naming_the_term(text: str, says: str) -> None:
    with pytest.raises(ValueError, match=says) as error:
        parse_corruption(text)
    assert "\n" not in str(error.value)


def test_spec_dict_is_json_and_names_every_term() -> None:
    spec = parse_corruption("outliers=0.05:30-80,misses=0.1:8")
    d = json.loads(json.dumps(spec.to_dict()))
    assert d["spec"] == str(spec)
    assert d["outliers"] == {"rate": 0.05, "displacement_px": [30.0, 80.0], "confidence": [0.9, 1.0]}
    assert d["misses"] == {"rate": 0.1, "burst": 8}
    assert set(d) == {"spec", *TERMS} and d["swap"] is None


def test_every_term_is_documented_with_its_detector_failure() -> None:
    text = DOCS.read_text()
    for name in TERMS:
        assert f"`{name}=" in text, name


# -- determinism and independence

def test_none_changes_nothing() -> None:
    z, c = _detections(100)
    out = corrupt(CorruptionSpec(), z, c, np.random.default_rng(0))
    assert np.array_equal(out.keypoints, z) and np.array_equal(out.confidence, c)
    r = out.record
    assert not (r.outlier.any() or r.swapped.any() or r.flipped.any() or r.reweighted.any() or r.missed.any())
    assert not r.jitter_px.any() and not r.gross.any()


def test_inputs_are_not_modified() -> None:
    z, c = _detections(50)
    z0, c0 = z.copy(), c.copy()
    _apply("flip=0.5,swap=0.5:fingers,jitter=3,confidence=shuffle,outliers=0.2:30-80,misses=0.2:3", detections=(z, c))
    assert np.array_equal(z, z0) and np.array_equal(c, c0)


def test_same_seed_same_corruption_other_seed_other() -> None:
    text = "swap=0.1,jitter=3:5,outliers=0.05:30-80,misses=0.1:8"
    a, b, other = _apply(text, seed=7), _apply(text, seed=7), _apply(text, seed=8)
    assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.confidence, b.confidence)
    assert np.array_equal(a.record.outlier, b.record.outlier) and np.array_equal(a.record.missed, b.record.missed)
    assert not np.array_equal(a.keypoints, other.keypoints)


def test_adding_a_term_leaves_the_others_draws_alone() -> None:
    alone = _apply("outliers=0.05:30-80", seed=3)
    more = _apply("outliers=0.05:30-80,misses=0.2:4,jitter=2", seed=3)
    assert np.array_equal(alone.record.outlier, more.record.outlier)
    missed = _apply("misses=0.2:4", seed=3).record.missed
    assert np.array_equal(missed, more.record.missed)
    # A different value of one term changes that term's pattern, never another's.
    assert np.array_equal(_apply("outliers=0.05:30-80,misses=0.3", seed=3).record.outlier, alone.record.outlier)


def test_missing_keypoints_stay_missing() -> None:
    z, c = _detections(400)
    c[:, 5:9] = 0.0
    out = _apply("jitter=3,confidence=redraw:0.5-1,outliers=0.3:30-80", detections=(z, c))
    assert np.all(out.confidence[:, 5:9] == 0.0) and not out.record.outlier[:, 5:9].any()


# -- each term's effect

def test_outliers_move_the_given_fraction_within_the_range_confidently() -> None:
    T, rate = 2000, 0.05
    z, c = _detections(T)
    out = _apply(f"outliers={rate}:30-80", detections=(z, c))
    moved = out.record.outlier
    # 42,000 Bernoulli(0.05) draws: the standard error of the fraction is 0.0011.
    assert abs(moved.mean() - rate) < 0.005
    distance = np.linalg.norm(out.keypoints - z, axis=2)
    assert np.all((distance[moved] >= 30.0 - 1e-9) & (distance[moved] <= 80.0 + 1e-9))
    assert abs(distance[moved].mean() - 55.0) < 2.0  # uniform lengths: mean 55, sd 14.4 over ~2100
    assert np.all(distance[~moved] == 0.0) and np.array_equal(out.confidence[~moved], c[~moved])
    assert np.all((out.confidence[moved] >= 0.9) & (out.confidence[moved] <= 1.0))
    mean_step = (out.keypoints - z)[moved].mean(axis=0)
    assert np.linalg.norm(mean_step) < 3.0  # uniform directions: no drift


@pytest.mark.parametrize("parts", ["tips", "fingers"])
def test_a_named_swap_exchanges_exactly_those_keypoints(parts: str) -> None:
    T = 1000
    z, c = _detections(T)
    out = _apply(f"swap=0.1:{parts}:index-middle", detections=(z, c))
    index, middle = FINGER_KEYPOINTS[1], FINGER_KEYPOINTS[2]
    a, b = (index[-1:], middle[-1:]) if parts == "tips" else (index, middle)
    frames = out.record.swapped.any(axis=1)
    assert abs(frames.mean() - 0.1) < 0.04  # 1000 frames: standard error 0.0095
    assert np.array_equal(out.keypoints[frames][:, a], z[frames][:, b])
    assert np.array_equal(out.keypoints[frames][:, b], z[frames][:, a])
    assert np.array_equal(out.confidence[frames][:, a], c[frames][:, b])
    others = np.setdiff1d(np.arange(21), np.concatenate([a, b]))
    assert np.array_equal(out.keypoints[:, others], z[:, others])
    assert np.array_equal(out.keypoints[~frames], z[~frames])
    assert np.array_equal(np.flatnonzero(out.record.swapped[frames][0]), np.sort(np.concatenate([a, b])))


def test_neighbour_swaps_exchange_one_neighbouring_pair_a_frame() -> None:
    z, c = _detections(800)
    out = _apply("swap=0.5:fingers", detections=(z, c))
    neighbour_sets = [set(FINGER_KEYPOINTS[FINGER_NAMES.index(f)]) | set(FINGER_KEYPOINTS[FINGER_NAMES.index(g)])
                      for f, g in NEIGHBOURS]
    seen = set()
    for t in np.flatnonzero(out.record.swapped.any(axis=1)):
        changed = set(np.flatnonzero(np.any(out.keypoints[t] != z[t], axis=1)))
        assert changed in neighbour_sets
        seen.add(frozenset(changed))
    assert len(seen) == len(NEIGHBOURS)  # every pair turns up in ~400 swapped frames


def _side(points: np.ndarray, wrist: np.ndarray, mcp: np.ndarray) -> np.ndarray:
    """Signed distance-like cross product of each point against the wrist -> middle MCP line."""
    axis, rel = mcp - wrist, points - wrist[:, None, :]
    return axis[:, None, 0] * rel[..., 1] - axis[:, None, 1] * rel[..., 0]


def test_flip_mirrors_the_hand_about_its_centre_line() -> None:
    T = 1000
    z, c = _detections(T)
    c[:100, WRIST] = 0.0  # no centre line: these frames cannot be mirrored
    out = _apply("flip=0.3", detections=(z, c))
    flipped = out.record.flipped
    assert not flipped[:100].any() and abs(flipped[100:].mean() - 0.3) < 0.05
    f = flipped
    w, m = z[f, WRIST], z[f, MIDDLE_MCP]
    assert np.allclose(out.keypoints[f][:, [WRIST, MIDDLE_MCP]], z[f][:, [WRIST, MIDDLE_MCP]])
    # A mirror keeps every distance to the line's points and swaps the side of the line.
    assert np.allclose(np.linalg.norm(out.keypoints[f] - w[:, None], axis=2), np.linalg.norm(z[f] - w[:, None], axis=2))
    assert np.allclose(np.linalg.norm(out.keypoints[f] - m[:, None], axis=2), np.linalg.norm(z[f] - m[:, None], axis=2))
    assert np.allclose(_side(out.keypoints[f], w, m), -_side(z[f], w, m))
    assert np.array_equal(out.keypoints[~f], z[~f]) and np.array_equal(out.confidence, c)
    assert out.record.gross[f].all() and not out.record.gross[~f].any()


def test_white_jitter_moves_the_whole_hand_with_the_given_rms() -> None:
    T, rms = 4000, 3.0
    z, c = _detections(T)
    out = _apply(f"jitter={rms}", detections=(z, c))
    step = out.keypoints - z
    assert np.allclose(step, step[:, :1])  # one offset for all 21 keypoints
    assert np.allclose(step[:, 0], out.record.jitter_px)
    # |offset|^2 is exponential: the mean square's relative standard error is 1/sqrt(T) = 1.6 %.
    assert abs(np.sqrt(np.mean(np.sum(step[:, 0] ** 2, axis=1))) / rms - 1.0) < 0.05
    lag1 = np.corrcoef(step[1:, 0, 0], step[:-1, 0, 0])[0, 1]
    assert abs(lag1) < 0.06


def test_correlated_jitter_keeps_its_rms_and_has_its_correlation_time() -> None:
    T, rms, tau = 20000, 4.0, 10.0
    out = _apply(f"jitter={rms}:{tau}", detections=_detections(T))
    offset = out.record.jitter_px
    # About T / (2 tau) = 1000 independent samples: a few per cent of standard error.
    assert abs(np.sqrt(np.mean(np.sum(offset ** 2, axis=1))) / rms - 1.0) < 0.12
    lag1 = np.mean([np.corrcoef(offset[1:, k], offset[:-1, k])[0, 1] for k in range(2)])
    assert abs(lag1 - np.exp(-1.0 / tau)) < 0.02


def test_random_misses_zero_whole_frames_at_the_given_rate() -> None:
    T = 4000
    out = _apply("misses=0.2", detections=_detections(T))
    missed = out.record.missed
    assert abs(missed.mean() - 0.2) < 0.03  # standard error 0.0063
    assert np.all(out.confidence[missed] == 0.0) and np.all(out.confidence[~missed] > 0.0)


def test_burst_misses_come_in_runs_of_the_burst_length_and_keep_the_rate() -> None:
    T, L = 20000, 8
    out = _apply(f"misses=0.2:{L}", detections=_detections(T))
    missed = out.record.missed
    assert abs(missed.mean() - 0.2) < 0.03
    starts, lengths = _runs(missed)
    # Runs of L frames may touch and merge: every run is a whole number of bursts, but one cut off at the end.
    complete = starts + lengths < T
    assert np.all(lengths[complete] % L == 0) and len(starts) > 100
    assert np.all(out.confidence[missed] == 0.0)


def test_shuffled_confidence_keeps_each_frames_values_and_moves_them() -> None:
    z, c = _detections(300)
    c[:, 0] = 0.0
    out = _apply("confidence=shuffle", detections=(z, c))
    assert np.array_equal(np.sort(out.confidence, axis=1), np.sort(c, axis=1))
    assert np.all(out.confidence[:, 0] == 0.0) and np.array_equal(out.keypoints, z)
    assert np.mean(out.confidence[:, 1:] == c[:, 1:]) < 0.1  # a random permutation of 20 fixes about one
    assert np.array_equal(out.record.reweighted, c > 0)


def test_redrawn_confidence_no_longer_tracks_the_old_one() -> None:
    z, c = _detections(2000)
    out = _apply("confidence=redraw:0.5-1", detections=(z, c))
    assert np.all((out.confidence >= 0.5) & (out.confidence <= 1.0))
    assert abs(np.corrcoef(out.confidence.ravel(), c.ravel())[0, 1]) < 0.03


def test_outliers_keep_their_confidence_whatever_the_confidence_term_says() -> None:
    out = _apply("confidence=redraw:0.1-0.2,outliers=0.1:30-80:0.95-1")
    moved = out.record.outlier
    assert np.all(out.confidence[moved] >= 0.95) and np.all(out.confidence[~moved] <= 0.2)


def test_gross_errors_leave_out_missed_frames() -> None:
    out = _apply("outliers=0.2:30-80,misses=0.3", T=400)
    gross = out.record.gross
    assert not gross[out.record.missed].any()
    assert np.array_equal(gross[~out.record.missed], out.record.outlier[~out.record.missed])


def test_shapes_are_checked() -> None:
    z, c = _detections(10)
    with pytest.raises(ValueError, match=r"\(T, 21, 2\)"):
        corrupt(CorruptionSpec(), z[:, :20], c, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"\(T, 21\)"):
        corrupt(CorruptionSpec(), z, c[:5], np.random.default_rng(0))


def test_terms_check_their_values_when_built_directly() -> None:
    with pytest.raises(ValueError, match="fraction"):
        Outliers(1.2, (30.0, 80.0))


def test_a_third_seed_stream_leaves_the_runs_tracker_and_occlusion_streams_alone() -> None:
    """Where ``--corrupt`` will draw from (issue 21): a third child of the run's seed, which leaves the two
    streams ``replay.runner.rngs`` gives today, and so every existing run, as they are."""
    from handreplay.replay.runner import rngs

    for seed in (0, 1, 12345):
        tracker, occlusion, _ = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
        today = rngs(seed)
        assert np.array_equal(tracker.random(8), today[0].random(8))
        assert np.array_equal(occlusion.random(8), today[1].random(8))
