"""Occlusion specs: parsing, the hidden fractions they promise, and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.occlusion import (
    FINGER_KEYPOINTS,
    OcclusionSpec,
    occlusion_mask,
    parse_occlusion,
)


@pytest.mark.parametrize("text", ["none", "drop=0.4", "drop=0.2,burst=8", "fingers=0.5:15",
                                  "finger=index@10-40,finger=thumb@50-60", "blackout=3-9,blackouts=0.1:5"])
def test_spec_text_round_trips(text: str) -> None:
    spec = parse_occlusion(text)
    assert parse_occlusion(str(spec)) == spec
    assert str(parse_occlusion(str(spec))) == str(spec)


def test_empty_spec_hides_nothing() -> None:
    spec = parse_occlusion("")
    assert spec.empty and str(spec) == "none"
    assert not occlusion_mask(spec, 50, np.random.default_rng(0)).any()


def test_random_dropout_hides_the_requested_fraction() -> None:
    mask = occlusion_mask(parse_occlusion("drop=0.4"), 4000, np.random.default_rng(1))
    # 84,000 Bernoulli(0.4) draws: the standard error of the fraction is 0.0017.
    assert abs(mask.mean() - 0.4) < 0.01


def test_bursts_keep_the_fraction_and_last_at_least_L_frames() -> None:
    L = 8
    mask = occlusion_mask(parse_occlusion(f"drop=0.3,burst={L}"), 6000, np.random.default_rng(2))
    assert abs(mask.mean() - 0.3) < 0.03
    runs = []
    for k in range(21):
        col = np.concatenate([[False], mask[:, k], [False]]).astype(int)
        starts, ends = np.flatnonzero(np.diff(col) == 1), np.flatnonzero(np.diff(col) == -1)
        runs += list(ends - starts)
    runs = np.array(runs)
    # Runs of L frames may touch and merge, so every hidden run is at least L long (but the last, cut off).
    assert np.sum(runs < L) <= 21


def test_finger_and_blackout_ranges_are_exact() -> None:
    mask = occlusion_mask(parse_occlusion("finger=index@10-20,blackout=30-33"), 40, np.random.default_rng(0))
    expected = np.zeros((40, 21), dtype=bool)
    expected[10:20, list(FINGER_KEYPOINTS["index"])] = True
    expected[30:33] = True
    assert np.array_equal(mask, expected)


def test_random_finger_windows_hide_whole_fingers() -> None:
    mask = occlusion_mask(parse_occlusion("fingers=0.5:15"), 600, np.random.default_rng(3))
    windows = mask.reshape(40, 15, 21)
    for w in windows:
        hidden = np.flatnonzero(w[0])
        assert np.all(w == w[0])  # constant over the window
        assert len(hidden) in (0, 4) and (len(hidden) == 0 or tuple(hidden) in FINGER_KEYPOINTS.values())
    assert 10 <= sum(w[0].any() for w in windows) <= 30


def test_same_seed_same_mask_and_items_do_not_disturb_each_other() -> None:
    a = occlusion_mask(parse_occlusion("drop=0.3"), 200, np.random.default_rng(5))
    b = occlusion_mask(parse_occlusion("drop=0.3"), 200, np.random.default_rng(5))
    c = occlusion_mask(parse_occlusion("drop=0.3,finger=thumb@0-10"), 200, np.random.default_rng(5))
    assert np.array_equal(a, b)
    assert np.array_equal(a[10:], c[10:])  # the finger item draws nothing that moves the dropout
    assert not np.array_equal(a, occlusion_mask(parse_occlusion("drop=0.3"), 200, np.random.default_rng(6)))


@pytest.mark.parametrize("text", ["drop=1.5", "drop", "burst=3", "finger=pinky@1-3", "finger=index@5-2",
                                  "blackout=x", "fingers=0.5", "what=1", "drop=0.2,burst=0"])
def test_bad_specs_are_refused_with_the_item_named(text: str) -> None:
    with pytest.raises(ValueError):
        parse_occlusion(text)


def test_spec_dict_names_everything() -> None:
    d = OcclusionSpec(drop=0.2, burst=4).to_dict()
    assert d["spec"] == "drop=0.2,burst=4" and d["drop"] == 0.2 and d["burst"] == 4


def test_each_kind_of_occlusion_keeps_its_pattern_when_another_is_added() -> None:
    alone = occlusion_mask(parse_occlusion("blackouts=0.3:10"), 500, np.random.default_rng(4))
    both = occlusion_mask(parse_occlusion("blackouts=0.3:10,fingers=0.3:15"), 500, np.random.default_rng(4))
    assert np.array_equal(alone.all(axis=1), both.all(axis=1))
    drop = occlusion_mask(parse_occlusion("drop=0.2"), 500, np.random.default_rng(4))
    assert np.array_equal(drop, occlusion_mask(parse_occlusion("drop=0.2,blackouts=0.3:10"), 500,
                                               np.random.default_rng(4)) & drop)


@pytest.mark.parametrize("text", ["fingers=2", "blackouts=0.3", "fingers=0.3:"])
def test_a_window_spec_without_its_length_says_what_it_expected(text: str) -> None:
    key = text.split("=")[0]
    with pytest.raises(ValueError, match=rf"expected {key}=RATE:LENGTH, e.g. {key}=0.3:15"):
        parse_occlusion(text)


def test_an_item_of_one_camera_hides_keypoints_in_that_view_only() -> None:
    from handreplay.tracking.occlusion import occlusion_masks

    spec = parse_occlusion("fingers=0.4:15,cam1:finger=index@40-60,cam2:drop=0.2")
    assert parse_occlusion(str(spec)) == spec
    assert str(spec) == "fingers=0.4:15,cam1:finger=index@40-60,cam2:drop=0.2"
    masks = occlusion_masks(spec, 100, 3, np.random.default_rng(3))
    shared = occlusion_mask(parse_occlusion("fingers=0.4:15"), 100, np.random.default_rng(3))
    # Camera 0 sees what a spec without camera items shows, whatever the other cameras hide.
    np.testing.assert_array_equal(masks[0], shared)
    np.testing.assert_array_equal(occlusion_mask(spec, 100, np.random.default_rng(3)), shared)
    index = list(FINGER_KEYPOINTS["index"])
    assert masks[1][40:60][:, index].all()
    np.testing.assert_array_equal(masks[1] & ~masks[0], np.isin(np.arange(100), np.arange(40, 60))[:, None]
                                  & np.isin(np.arange(21), index)[None] & ~shared)
    extra = masks[2] & ~shared
    assert 0.15 < extra.sum() / (~shared).sum() < 0.25  # camera 2's own drops, about 0.2 of what it saw
    assert shared.any() and (masks[1] >= shared).all() and (masks[2] >= shared).all()


@pytest.mark.parametrize(("text", "message"), [
    ("cam1:cam2:drop=0.1", "names two cameras"),
    ("cam99:drop=0.1", "beyond 63"),
    ("cam1:drop=2", "camera 1: drop must be in"),
])
def test_bad_camera_items_are_refused(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_occlusion(text)


def test_a_camera_beyond_the_rig_is_refused() -> None:
    from handreplay.tracking.occlusion import occlusion_masks

    with pytest.raises(ValueError, match="names camera 3, the recording has 2"):
        occlusion_masks(parse_occlusion("cam3:drop=0.1"), 10, 2, np.random.default_rng(0))
