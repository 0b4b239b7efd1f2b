"""The particle filter trackers ``pf`` and ``pf-free`` on slices of the demo recording."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import read_recording
from handreplay.tracking.particle_filter import ParticleFilter
from handreplay.tracking.tracker import MODEL_FREE, Estimate, Observation

DEMO = "recordings/demo.mcap"
PRIORS = "recordings/priors.npz"
POSE = load_priors(PRIORS).pose_prior()


@pytest.fixture(scope="module")
def rec():
    return read_recording(DEMO)


@pytest.fixture(scope="module")
def models():
    return load_priors(PRIORS).models()


def _observations(rec, start: int, stop: int) -> list[Observation]:
    return [Observation.from_array(rec.keypoints[i]) for i in range(start, stop)]


def _run(pf: ParticleFilter, obs: list[Observation], *, ancestors: bool = False):
    ests = [pf.start(obs[0])]
    anc = [None]
    for o in obs[1:]:
        ests.append(pf.step(o))
        anc.append(None if pf.ancestors is None else pf.ancestors.copy())
    return (ests, anc) if ancestors else ests


def _same(a: Estimate, b: Estimate) -> bool:
    ca, cb = a.particles, b.particles
    arrays = [(a.pose, b.pose), (a.joints, b.joints), (a.latent, b.latent), (ca.poses, cb.poses), (ca.weights, cb.weights),
              (ca.model_ids, cb.model_ids), (ca.phases, cb.phases), (ca.latents, cb.latents)]
    return (all(np.array_equal(x, y, equal_nan=True) for x, y in arrays) and a.model == b.model
            and a.decision == b.decision and ca.ess == cb.ess and ca.resampled == cb.resampled)


def test_same_seed_is_bit_identical_and_another_seed_differs(rec, models) -> None:
    obs = _observations(rec, 55, 75)
    run = [_run(ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(s), pose_prior=POSE, n_particles=150), obs)
           for s in (5, 5, 6)]
    assert all(_same(a, b) for a, b in zip(run[0], run[1]))
    assert not np.array_equal(run[0][-1].particles.poses, run[2][-1].particles.poses)


def test_cloud_is_well_formed_and_resampling_follows_the_ess(rec, models) -> None:
    obs = _observations(rec, 55, 85)
    n = 200
    for threshold in (0.0, 0.5, 1.0):
        pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(1), pose_prior=POSE, n_particles=n, ess_threshold=threshold)
        ests, anc = _run(pf, obs, ancestors=True)
        for t, e in enumerate(ests):
            c = e.particles
            assert c.poses.shape == (n, 27) and c.latents.shape == (n, 4)
            assert np.all(np.isfinite(c.weights)) and np.all(c.weights >= 0) and c.weights.sum() == pytest.approx(1.0)
            assert c.ess == pytest.approx(1.0 / np.sum(c.weights**2))
            assert c.resampled == (c.ess < threshold * n)
            free = c.model_ids == 0
            assert np.all(np.isnan(c.phases[free])) and np.all(np.isnan(c.latents[free]))
            assert np.all((c.phases[~free] >= 0) & (c.phases[~free] <= 1)) and np.all(np.isfinite(c.latents[~free]))
            assert np.allclose(np.linalg.norm(c.poses[:, 3:7], axis=1), 1.0)
            if t + 1 < len(ests):
                # Without resampling every particle is its own parent.
                assert c.resampled or np.array_equal(anc[t + 1], np.arange(n))
        if threshold == 0.0:
            assert not any(e.particles.resampled for e in ests)
        if threshold == 1.0:
            assert all(e.particles.resampled for e in ests)


@pytest.mark.parametrize("shift_iterations", [0, 1])
def test_phase_never_decreases_along_a_lineage_and_completed_actions_become_free(rec, models, shift_iterations) -> None:
    # A fast phase rate makes many particles complete their action within the slice
    # (without the mean shift, which holds the phases to the data, most of them).
    pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(2), pose_prior=POSE, n_particles=200, phase_rate=0.15,
                        p_enter=0.05, shift_iterations=shift_iterations)
    ests, anc = _run(pf, _observations(rec, 55, 90), ancestors=True)
    checked = completed = 0
    for t in range(1, len(ests)):
        prev, cur, parent = ests[t - 1].particles, ests[t].particles, anc[t]
        same_action = (cur.model_ids > 0) & (cur.model_ids == prev.model_ids[parent])
        assert np.all(cur.phases[same_action] >= prev.phases[parent][same_action])
        checked += int(same_action.sum())
        # A particle whose parent reached the end of its action is free now.
        done = (prev.model_ids[parent] > 0) & (prev.phases[parent] >= 1.0)
        assert np.all(cur.model_ids[done] == 0)
        completed += int(done.sum())
    assert checked > 1000 and (completed > 50 or shift_iterations)


def test_evidence_is_minus_inf_for_models_without_particles(rec, models) -> None:
    pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE, n_particles=100)
    first = pf.start(_observations(rec, 0, 1)[0])
    ev = first.decision.log_evidence
    assert set(ev) == set(pf.model_names) and np.isfinite(ev[MODEL_FREE])
    assert all(ev[name] == -np.inf for name in pf.model_names[1:])
    second = pf.step(_observations(rec, 1, 2)[0])
    present = set(np.unique(second.particles.model_ids))
    for m, name in enumerate(pf.model_names):
        assert np.isfinite(second.decision.log_evidence[name]) == (m in present)


@pytest.mark.parametrize("with_models", [True, False])
def test_tracks_the_start_of_the_demo(rec, models, with_models: bool) -> None:
    # Measured (300 particles, frames 0-59, the recording's noisy keypoints): 3.9-5.4 mm for seeds 0 and 1.
    pf = ParticleFilter(rec.camera, rec.shape, models if with_models else None, np.random.default_rng(0), pose_prior=POSE, n_particles=300)
    ests = _run(pf, _observations(rec, 0, 60))
    J = np.array([e.joints for e in ests])
    err_mm = 1000 * np.linalg.norm(J - rec.joints[:60], axis=-1).mean()
    assert err_mm < 8.0
    kp_px = np.linalg.norm(np.array([e.keypoints for e in ests]) - rec.keypoints[:60, :, :2], axis=-1).mean()
    assert kp_px < 4.0


def test_recognises_the_action_of_a_demo_slice(rec, models) -> None:
    # Frames 270-319 hold one lateral_key execution (277-311). Measured with 300 particles:
    # 0.86 and 1.0 of its frames decided right for seeds 0 and 1 (before the Laplace
    # evidence and the matched entry: 0.54 and 0.77).
    start, stop = 270, 320
    pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(1), pose_prior=POSE, n_particles=300)
    decided = np.array([e.decision.model for e in _run(pf, _observations(rec, start, stop))])
    labels = np.array(rec.labels[start:stop])
    action = labels != MODEL_FREE
    assert np.mean(decided[action] == labels[action]) > 0.7
    assert Counter(decided[action]).most_common(1)[0][0] == "lateral_key"


def test_entrants_start_where_the_posture_matches_the_action(rec, models) -> None:
    # Entry proposal: the grid phase in [0, entry_phase] whose PPCA density of the free
    # optimum's angles is highest, per action; for a posture of the action's own mean
    # motion it is that posture's phase (to the grid step).
    pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE, n_particles=20)
    pf.start(_observations(rec, 0, 1)[0])
    step = pf._entry_grid[1] - pf._entry_grid[0]
    for k, model in enumerate(models.values()):
        for mu in (0.1, 0.25, 0.4):
            found = pf._entry_phases(model.pose(mu, np.zeros(model.n_components)))[k]
            assert abs(found - mu) <= step


def test_evidence_and_estimate_settings_leave_the_cloud_alone(rec, models) -> None:
    obs = _observations(rec, 55, 62)
    default = _run(ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(3), pose_prior=POSE, n_particles=100), obs)
    for kwargs in ({"evidence": "particles"}, {"refine_estimate": 0}, {"estimate": "mean"}):
        other = _run(ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(3), pose_prior=POSE, n_particles=100, **kwargs),
                     obs)
        for a, b in zip(default, other):
            # The evidence only feeds the criterion and the estimate is read off the cloud.
            assert np.array_equal(a.particles.poses, b.particles.poses)
            assert np.array_equal(a.particles.weights, b.particles.weights)
            for name in models:
                assert np.isfinite(a.decision.log_evidence[name]) == np.isfinite(b.decision.log_evidence[name])
        assert not all(np.array_equal(a.pose, b.pose) for a, b in zip(default, other))


def test_pf_free_has_only_free_particles(rec) -> None:
    pf = ParticleFilter(rec.camera, rec.shape, None, np.random.default_rng(0), n_particles=100)
    assert pf.name == "pf-free" and pf.model_names == (MODEL_FREE,)
    ests = _run(pf, _observations(rec, 60, 75))
    for e in ests:
        assert e.model == MODEL_FREE and e.decision.model == MODEL_FREE and np.isnan(e.phase) and e.latent.size == 0
        assert np.all(e.particles.model_ids == 0) and e.particles.latents.shape == (100, 0)


def test_names_and_settings(rec, models) -> None:
    pf = ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE)
    assert pf.name == "pf" and pf.model_names == (MODEL_FREE, *models)
    assert ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE, name="mine").name == "mine"
    settings = pf.settings()
    assert json.loads(json.dumps(settings)) == settings
    assert settings["n_particles"] == 1000 and settings["models"] == list(models)


def test_step_before_start_raises(rec, models) -> None:
    with pytest.raises(RuntimeError):
        ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE).step(_observations(rec, 0, 1)[0])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_particles": 1},
        {"n_particles": 10.5},
        {"sigma_px": 0.0},
        {"sigma_translation": -1.0},
        {"sigma_angle": float("nan")},
        {"phase_rate": 0.0},
        {"phase_rate_spread": -0.1},
        {"sigma_latent": 1.0},
        {"ess_threshold": 1.5},
        {"p_enter": 0.5},  # times 5 actions > 1
        {"entry_phase": 1.0},
        {"shift_iterations": -1},
        {"shift_regularisation": -1.0},
        {"rate_jitter": -0.1},
        {"entry_spread": 1.5},
        {"evidence": "mean"},
        {"estimate": "mode"},
        {"refine_estimate": -1},
        {"model_floor": 0.2},  # times 6 models > 1
        {"init_spread": 0.0},
    ],
)
def test_bad_settings_raise(rec, models, kwargs) -> None:
    with pytest.raises(ValueError):
        ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE, **kwargs)


def test_bad_models_raise(rec, models) -> None:
    with pytest.raises(ValueError):
        ParticleFilter(rec.camera, rec.shape, {MODEL_FREE: next(iter(models.values()))}, np.random.default_rng(0))


def test_estimate_is_the_learnt_priors_filter_step_and_thesis_has_none(rec, models) -> None:
    """prior="filter": every estimate is the filter's posterior (near the data where keypoints are seen);
    prior="thesis": the estimate is the decided model's optimum, with no filter step."""
    obs = _observations(rec, 200, 240)
    est = _run(ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), pose_prior=POSE,
                              n_particles=100), obs)
    assert all(e.prior_step is not None and e.pose.tobytes() == e.prior_step.pose.tobytes() for e in est)
    px = np.array([np.linalg.norm(e.keypoints - rec.keypoints[200 + i, :, :2], axis=1).mean() for i, e in enumerate(est)])
    assert np.median(px) < 3.0
    thesis = _run(ParticleFilter(rec.camera, rec.shape, models, np.random.default_rng(0), prior="thesis",
                                 n_particles=100), obs)
    assert all(e.prior_step is None for e in thesis)
    # the filter acts on the estimate only: the clouds are the same
    assert all(np.array_equal(a.particles.poses, b.particles.poses) for a, b in zip(est, thesis))
