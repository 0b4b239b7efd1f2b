"""tracking.registry and tracking.tracker_settings: each tracker is described once, the description says
what the tracker does, and every setting reaches ``settings()`` and so the run id.

tests/data/tracker_settings.json holds every tracker's ``settings()`` as the code computed it before the
settings became dataclasses (bundled priors, 300 particles): existing runs keep their ids only while
these stay equal. Do not rewrite it for a refactor."""

from __future__ import annotations

import inspect
import json
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import handreplay.replay.pipeline as pipeline
from handreplay.common.errors import InputError
from handreplay.formats.priors_file import load_priors
from handreplay.formats.recording_io import RecordingReader
from handreplay.replay.pipeline import BUNDLED_DEMO, BUNDLED_PRIORS, RunSpec, prepare
from handreplay.tracking.lm_tracker import LMTracker
from handreplay.tracking.particle_filter import ParticleFilter
from handreplay.tracking.registry import DESCRIPTIONS, FAMILIES, TRACKERS, VARIANTS, TrackerInfo, describe, make_tracker
from handreplay.tracking.switching import SwitchingSettings
from handreplay.tracking.tracker import Observation
from handreplay.tracking.tracker_settings import LMSettings, PFSettings, in_effect

STORED = Path(__file__).resolve().parent / "data" / "tracker_settings.json"
PRIORS = load_priors(BUNDLED_PRIORS)


@pytest.fixture(scope="module")
def demo() -> Any:
    with RecordingReader(BUNDLED_DEMO) as reader:
        observations = [Observation.from_array(f.keypoints) for f, _ in zip(reader.frames(), range(4))]
        return reader.camera, reader.shape, observations


def _tracker(name: str, demo: Any, **overrides: Any) -> Any:
    camera, shape, _ = demo
    return make_tracker(name, camera, shape, PRIORS.models(), np.random.default_rng(0), n_particles=300,
                        pose_prior=PRIORS.pose_prior(), **overrides)


def _changed(f: Any, value: Any) -> Any:
    """Another valid value of settings field ``f`` (now ``value``)."""
    choices = f.metadata.get("choices", ())
    if choices:
        return next(c for c in choices if c != value)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    return 0.5 * value  # every float setting's range holds half its default


def _setting_paths() -> list[tuple[str, str, str | None]]:
    """(tracker, field, switching field or None): every setting of each family, on the tracker where all act."""
    paths = []
    for tracker, settings_type in (("lm", LMSettings), ("pf", PFSettings)):
        for f in fields(settings_type):
            if f.name == "switching":
                paths += [(tracker, f.name, s.name) for s in fields(SwitchingSettings)]
            else:
                paths.append((tracker, f.name, None))
    return paths


def _run_id(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, tracker: str, **overrides: Any) -> str:
    """The run id ``prepare`` gives a run of ``tracker`` built with ``overrides``."""
    def built(*args: Any, **kwargs: Any) -> Any:
        return make_tracker(*args, **{**kwargs, **overrides})

    monkeypatch.setattr(pipeline, "make_tracker", built)
    spec = RunSpec(tracker=tracker, rerun="none", foxglove=False, recovery=False, shape="recording",
                   out=tmp_path / "run.mcap")
    with prepare(spec, priors=PRIORS) as prepared:
        return prepared.run_id


@pytest.mark.parametrize(("tracker", "name", "inner"), _setting_paths(),
                         ids=lambda v: str(v) if v is not None else "")
def test_every_setting_reaches_settings_and_changes_the_run_id(tmp_path, monkeypatch, tracker, name, inner) -> None:
    info = describe(tracker)
    default = info.settings()
    if inner is None:
        f = next(f for f in fields(default) if f.name == name)
        override = {name: _changed(f, getattr(default, name))}
    else:
        switching = default.switching
        f = next(f for f in fields(switching) if f.name == inner)
        override = {name: replace(switching, **{inner: _changed(f, getattr(switching, inner))})}
    base = _run_id(tmp_path, monkeypatch, tracker)
    assert _run_id(tmp_path, monkeypatch, tracker, **override) != base, f"{tracker}: {name} {inner or ''} left out"


def test_trackers_take_settings_only_through_their_settings_class() -> None:
    # A constructor parameter outside the settings class would run without reaching settings() and the run id.
    data = {"camera", "shape", "models", "rng", "name", "pose_prior", "settings", "overrides"}
    for cls in (LMTracker, ParticleFilter):
        assert set(inspect.signature(cls).parameters) <= data, cls


def test_every_tracker_records_the_settings_it_recorded_before(demo) -> None:
    # Existing runs' ids (and sweeps' tables) hang on these keys and values.
    stored = json.loads(STORED.read_text())
    assert set(stored) == set(TRACKERS)
    for name in TRACKERS:
        assert _tracker(name, demo).settings() == stored[name], name


def test_a_setting_left_out_of_settings_has_no_effect_there(demo) -> None:
    """The ``needs`` settings are left out where they do nothing; changing them there changes no estimate."""
    camera, shape, observations = demo
    inert = {"prior": "thesis", "global_motion": "fit", "regime": "pooled", "filter_iterations": 3}
    cases = [("lm-free", {**inert, "supervise": "fit"}), ("pf-free", {**inert, "filter_refine": 0, "restart_px": 1.0}),
             ("lm-thesis", {k: v for k, v in inert.items() if k != "prior"}),
             ("pf-thesis", {"global_motion": "fit", "filter_refine": 0, "restart_px": 1.0})]
    for name, changes in cases:
        a, b = _tracker(name, demo), _tracker(name, demo, **changes)
        assert a.settings() == b.settings()
        assert not {f.name for f in in_effect(a.config, actions=len(a.model_names) > 1)} & set(changes)
        for i, observation in enumerate(observations):
            ea, eb = (t.start(observation) if i == 0 else t.step(observation) for t in (a, b))
            np.testing.assert_array_equal(ea.pose, eb.pose, err_msg=name)


@pytest.mark.parametrize("name", TRACKERS)
def test_each_description_says_what_its_tracker_does(demo, name) -> None:
    info = describe(name)
    tracker = _tracker(name, demo)
    _, _, observations = demo
    estimates = [tracker.start(observations[0]), tracker.step(observations[1])]
    for estimate in estimates:
        assert (estimate.particles is not None) == info.has_particles
        assert (estimate.fits is not None) == info.has_fits
        assert (estimate.prior_step is not None) == info.can_smooth  # what the smoother runs backward over
    assert (len(tracker.model_names) > 1) == info.uses_priors
    assert isinstance(tracker.config, FAMILIES[info.family])
    assert {k: tracker.settings()[k] for k in info.overrides} == dict(info.overrides)
    camera, shape, _ = demo
    if info.needs_pose_prior:
        with pytest.raises(ValueError, match="pose prior"):
            make_tracker(name, camera, shape, PRIORS.models(), np.random.default_rng(0))
    else:
        make_tracker(name, camera, shape, PRIORS.models(), np.random.default_rng(0))
    if info.uses_priors:
        with pytest.raises(ValueError, match="needs action priors"):
            make_tracker(name, camera, shape, None, np.random.default_rng(0))


@pytest.mark.parametrize("name", TRACKERS)
def test_smooth_is_accepted_exactly_by_the_trackers_that_can_smooth(tmp_path, name) -> None:
    spec = RunSpec(tracker=name, smooth="interval", rerun="none", foxglove=False, recovery=False, shape="recording",
                   particles=50, out=tmp_path / "run.mcap")
    if describe(name).can_smooth:
        prepare(spec, priors=PRIORS).close()
    else:
        with pytest.raises(InputError, match="--smooth needs"):
            prepare(spec, priors=PRIORS)


def test_an_unknown_tracker_fails_naming_the_known_ones(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown tracker 'pf-fre'") as error:
        describe("pf-fre")
    assert all(name in str(error.value) for name in TRACKERS)
    with pytest.raises(InputError, match="unknown tracker 'pf-fre'"):
        prepare(RunSpec(tracker="pf-fre", rerun="none", out=tmp_path / "run.mcap"))


def test_the_table_is_the_one_source_of_the_public_names() -> None:
    assert TRACKERS == tuple(DESCRIPTIONS) and all(DESCRIPTIONS[n].name == n for n in TRACKERS)
    assert VARIANTS == {n: (i.family, dict(i.overrides)) for n, i in DESCRIPTIONS.items() if n in VARIANTS}
    assert {"pf", "lm", "pf-free", "lm-free"} <= set(TRACKERS) - set(VARIANTS)
    assert all(info.description for info in DESCRIPTIONS.values())


def test_a_misspelt_override_fails_when_the_tracker_is_declared() -> None:
    with pytest.raises(TypeError, match="sigma_pix"):
        TrackerInfo("lm-sharp", "lm", True, "lm with a finer pixel scale", {"sigma_pix": 1.0})
    with pytest.raises(ValueError, match="sigma_px"):
        TrackerInfo("lm-sharp", "lm", True, "lm with a finer pixel scale", {"sigma_px": -1.0})
    with pytest.raises(ValueError, match="family"):
        TrackerInfo("kf", "kf", False, "a Kalman filter")


def test_keyword_settings_build_the_settings_object_and_stay_frozen(demo) -> None:
    camera, shape, _ = demo
    lm = LMTracker(camera, shape, sigma_px=3, max_nfev_free=9)
    assert lm.config == LMSettings(sigma_px=3.0, max_nfev_free=9) and lm.sigma_px == 3.0
    assert LMTracker(camera, shape, settings=LMSettings(sigma_px=3.0), max_nfev_free=9).config == lm.config
    with pytest.raises(AttributeError, match="is a setting"):
        lm.sigma_px = 1.0
    with pytest.raises(TypeError, match="sigma_pix"):
        LMTracker(camera, shape, sigma_pix=3.0)
    pf = ParticleFilter(camera, shape, None, np.random.default_rng(0), n_particles=20, switching=None)
    assert pf.config == PFSettings(n_particles=20)  # switching=None: the family's default (PF_SWITCHING)
    with pytest.raises(ValueError, match="integer"):
        PFSettings(n_particles=20.0)


def test_a_quiet_setting_is_recorded_only_away_from_its_default(demo) -> None:
    """``supervise`` came after runs were recorded: at its default (what they did) it stays out of ``settings()``,
    so their run ids hold; any other value is recorded and so changes the run id."""
    camera, shape, _ = demo
    priors = load_priors(BUNDLED_PRIORS)

    def settings(**overrides: object) -> dict[str, object]:
        return make_tracker("lm", camera, shape, priors.models(), np.random.default_rng(0),
                            pose_prior=priors.pose_prior(), **overrides).settings()

    assert "supervise" not in settings() and settings(supervise="estimate") == settings()
    assert settings(supervise="fit")["supervise"] == "fit"


# -- the kernels a tracker reaches: what a first run's compile announcement counts (issue 26)


def _kernel_names() -> set[str]:
    from handreplay.tracking import kernels
    from handreplay.tracking.kernels import jit

    for name in kernels.MODULES:
        getattr(kernels, name)
    return {jit.kernel_name(k) for k in jit._KERNELS}


def test_reached_kernels_name_real_kernels_and_lm_free_reaches_no_pf_ones() -> None:
    from handreplay.tracking.kernels import jit
    from handreplay.tracking.registry import reached_kernels

    every = _kernel_names()
    for name in TRACKERS:
        assert reached_kernels(name) <= every and reached_kernels(name, views=3) <= every, name
    lm_free = jit.with_callees(reached_kernels("lm-free"))
    assert not {k for k in lm_free if k.split(".")[0] in ("particle", "pose_filter", "action_fit", "motion")}
    assert {"trig.sincos", "hand.chain", "least_squares.lm_update"} <= lm_free  # callees compile with their callers
    pf = jit.with_callees(reached_kernels("pf"))
    assert {"particle.pf_refine", "pose_filter.filter_update", "motion.action_pose"} <= pf
    assert "action_fit.action_fit_terms" not in pf and "action_fit.action_fit_terms" in reached_kernels("lm")
    assert len(lm_free) < len(jit.with_callees(reached_kernels("lm"))) < len(pf) < len(every) + 1


_PENDING = """
import json, sys
from pathlib import Path
from handreplay.replay.pipeline import BUNDLED_DEMO, RunSpec, prepare
from handreplay.replay import runner
from handreplay.tracking.kernels import jit
jit._cached = lambda kernel: False  # an empty disk cache
out = {}
for name in sys.argv[1:]:
    with prepare(RunSpec(BUNDLED_DEMO, tracker=name, rerun="none",
                         out=Path("unused.run.mcap"), frames="0:5")) as p:
        out[name] = runner.pending_kernels(p.tracker)
out["all"] = runner.pending_kernels()
print(json.dumps(out))
"""


def test_a_first_runs_announcement_counts_what_its_tracker_compiles(tmp_path: Path) -> None:
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", _PENDING, "lm-free", "pf", "lm"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=300, env={**__import__("os").environ, "PYTHONPATH": str(root)},
                         check=False)
    assert out.returncode == 0, out.stderr
    pending = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(pending["all"]) == len(_kernel_names())  # the fresh process has compiled nothing
    assert not [k for k in pending["lm-free"] if k.startswith(("particle.", "pose_filter.", "action_fit."))]
    assert 8 <= len(pending["lm-free"]) <= 12 < len(pending["lm"]) < len(pending["pf"]) <= len(pending["all"])
    assert "particle.pf_refine" in pending["pf"] and "particle.pf_refine" not in pending["lm"]


_REACHED = """
import json, sys
from pathlib import Path
from handreplay.replay.pipeline import BUNDLED_DEMO, RunSpec, prepare
from handreplay.tracking.kernels import jit
from handreplay.tracking.registry import reached_kernels
name = sys.argv[1]
with prepare(RunSpec(BUNDLED_DEMO, tracker=name, rerun="none",
                     out=Path("unused.run.mcap"), frames="0:5")) as p:
    p.compile()  # the warm-up: loads from the disk cache (or compiles) what the tracker's steps reach
    used = sorted(jit.kernel_name(k) for k in jit._KERNELS if k.overloads)
print(json.dumps([used, sorted(jit.with_callees(reached_kernels(name)))]))
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", TRACKERS)
def test_a_trackers_warm_up_reaches_only_the_kernels_the_registry_names(name: str, tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", _REACHED, name], cwd=tmp_path, capture_output=True, text=True,
                         timeout=600, env={**os.environ, "PYTHONPATH": str(root)}, check=False)
    assert out.returncode == 0, out.stderr
    used, reached = json.loads(out.stdout.strip().splitlines()[-1])
    assert used and set(used) <= set(reached), sorted(set(used) - set(reached))
