"""The switching criterion: the HMM forward recursion, hysteresis and completion."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.tracking.switching import SwitchingCriterion, SwitchingSettings

NAMES = ("free", "grasp", "pinch")


def test_one_step_matches_the_forward_recursion_by_hand() -> None:
    s = SwitchingSettings(p_enter=0.1, p_abort=0.05, temperature=0.5, floor=1e-9)
    c = SwitchingCriterion(NAMES, s)
    ev = np.array([-3.0, -1.0, -2.0])
    d = c.update(ev)
    post0 = np.array([1.0, 1e-9, 1e-9]) / (1 + 2e-9)
    T = np.array([[0.9, 0.05, 0.05], [0.05, 0.95, 0.0], [0.05, 0.0, 0.95]])
    expected = (post0 @ T) * np.exp(0.5 * ev)
    expected /= expected.sum()
    assert np.allclose([d.posterior[n] for n in NAMES], expected, rtol=1e-6)
    assert d.log_evidence == {"free": -3.0, "grasp": -1.0, "pinch": -2.0}
    assert abs(sum(d.posterior.values()) - 1.0) < 1e-12


def test_switch_needs_min_frames_of_lead_and_then_holds() -> None:
    s = SwitchingSettings(min_frames=3, enter_threshold=0.8)
    c = SwitchingCriterion(NAMES, s)
    strong = {"free": -40.0, "grasp": 0.0, "pinch": -40.0}
    reasons = [c.update(strong).reason for _ in range(6)]
    models = []
    c.reset()
    for _ in range(6):
        models.append(c.update(strong).model)
    first = models.index("grasp")
    # The posterior must first pass the threshold, then lead for min_frames frames.
    assert first >= s.min_frames - 1
    assert reasons[first] == "evidence" and set(reasons[:first]) <= {"hold", "pending"}
    assert models[first:] == ["grasp"] * (6 - first)


def test_single_frames_of_contrary_evidence_do_not_flip_the_decision() -> None:
    c = SwitchingCriterion(NAMES, SwitchingSettings(min_frames=3, temperature=0.3))
    rng = np.random.default_rng(0)
    decided = []
    for t in range(200):
        ev = {"free": 0.0, "grasp": -5.0, "pinch": -5.0}
        if t % 7 == 3:  # an isolated frame that looks like a grasp
            ev = {"free": -8.0, "grasp": 0.0, "pinch": -8.0}
        ev = {k: v + rng.normal(0, 0.5) for k, v in ev.items()}
        decided.append(c.update(ev).model)
    assert set(decided) == {"free"}


def test_completion_returns_to_free_and_moves_the_mass() -> None:
    c = SwitchingCriterion(NAMES, SwitchingSettings(min_frames=1))
    c.reset("grasp")
    d = c.update({"free": -1.0, "grasp": 0.0, "pinch": -1.0}, phase=0.5)
    assert d.model == "grasp" and not d.switched
    d = c.update({"free": -1.0, "grasp": 0.0, "pinch": -1.0}, phase=0.99)
    assert d.model == "free" and d.previous == "grasp" and d.switched and d.reason == "completed"
    assert d.posterior["grasp"] < 1e-3


def test_an_action_never_jumps_straight_into_another() -> None:
    c = SwitchingCriterion(NAMES, SwitchingSettings(floor=1e-9, p_abort=0.01))
    c.reset("grasp")
    d = c.update({"free": -50.0, "grasp": -50.0, "pinch": 0.0})
    # pinch is reachable only through free (T[grasp, pinch] = 0): one frame cannot make it likely.
    assert d.posterior["pinch"] < 0.05 and d.model == "grasp"


def test_missing_models_get_no_support_and_bad_input_is_refused() -> None:
    c = SwitchingCriterion(NAMES)
    d = c.update({"free": 0.0, "grasp": -np.inf, "pinch": -np.inf})
    assert d.posterior["free"] > 0.99
    with pytest.raises(ValueError):
        c.update({"free": 0.0, "grasp": 0.0})
    with pytest.raises(ValueError):
        c.update([0.0, np.nan, 0.0])
    with pytest.raises(ValueError):
        SwitchingCriterion(("grasp", "free"))
    with pytest.raises(ValueError):
        SwitchingSettings(p_enter=1.5)
    with pytest.raises(ValueError):
        SwitchingSettings(min_frames=0)


def test_free_only_tracker_has_a_trivial_chain() -> None:
    c = SwitchingCriterion(("free",))
    for _ in range(3):
        d = c.update([-10.0])
    assert d.model == "free" and d.posterior == {"free": 1.0}


def test_a_new_action_is_reached_through_free_with_reason_abort() -> None:
    c = SwitchingCriterion(NAMES, SwitchingSettings(min_frames=2, p_abort=0.05))
    c.reset("grasp")
    decisions = [c.update({"free": -30.0, "grasp": -30.0, "pinch": 0.0}) for _ in range(40)]
    changes = [(d.previous, d.model, d.reason) for d in decisions if d.switched]
    assert changes[0] == ("grasp", "free", "abort")
    assert ("free", "pinch", "evidence") in changes
    assert all(not (a != "free" and b != "free") for a, b, _ in changes)
