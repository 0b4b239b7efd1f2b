"""Training action priors from recordings, and the priors file (format, determinism, validation)."""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.formats.priors_file import FORMAT_NAME, load_priors, priors_bytes, save_priors
from handreplay.formats.recording import FREE_LABEL, Execution, Recording, SequenceInfo
from handreplay.replay.training import TrainingSource, train_priors
from handreplay.tracking.alignment import frame_phases, resample_phases
from handreplay.tracking.camera import Camera
from handreplay.tracking.hand_model import default_shape
from handreplay.tracking.motion_model import classify

ACTIONS = ("grip", "pinch")


def _motion(action: str, phase: np.ndarray, latent: np.ndarray) -> np.ndarray:
    """Known finger-angle motion of an action: a mean curve plus two latent modes."""
    rng = np.random.default_rng(sum(map(ord, action)))
    amp, drift, m1, m2 = rng.uniform(-1.0, 1.0, (4, 20))
    p = phase[:, None]
    return amp * np.sin(np.pi * p) + drift * p + latent[0] * 0.2 * m1 * p + latent[1] * 0.1 * m2 * np.sin(np.pi * p)


def _recording(seed: int, executions_per_action: int = 3, *, annotate: bool = True, poses: bool = True) -> Recording:
    rng = np.random.default_rng(seed)
    angles: list[np.ndarray] = []
    labels: list[str] = []
    execs: list[Execution] = []
    frame = 0
    for k in range(executions_per_action):
        for action in ACTIONS:
            free = int(rng.integers(3, 8))
            angles.append(np.full((free, 20), 0.1))
            labels += [FREE_LABEL] * free
            frame += free
            T = int(rng.integers(20, 40))
            middle = int(rng.integers(int(0.35 * T), int(0.65 * T)))
            phase = frame_phases(T, (0, middle, T - 1))
            angles.append(_motion(action, phase, rng.normal(size=2)) + 0.005 * rng.normal(size=(T, 20)))
            labels += [action] * T
            execs.append(Execution(action, frame, frame + middle, frame + T - 1))
            frame += T
    A = np.concatenate(angles)
    n = len(A)
    pose = np.zeros((n, 27))
    pose[:, 2] = 0.5
    pose[:, 3] = 1.0
    pose[:, 7:] = A
    kp = np.zeros((n, 21, 3), dtype=np.float32)
    return Recording(
        keypoints=kp,
        timestamps_ns=np.arange(n, dtype=np.int64) * 33_333_333,
        camera=Camera(),
        shape=default_shape(),
        poses=pose if poses else None,
        labels=labels,
        info=SequenceInfo(subject=f"s{seed}", executions=execs if annotate else [], actions=list(ACTIONS)),
    )


def _sources(seeds=(1, 2, 3), **kwargs) -> list[TrainingSource]:
    return [TrainingSource(f"rec{s}.mcap", hashlib.sha256(str(s).encode()).hexdigest(), _recording(s, **kwargs)) for s in seeds]


@pytest.fixture(scope="module")
def priors():
    return train_priors(_sources(), n_components=2, code_version={"handreplay": "test"})


def test_training_recovers_known_motion_and_classifies(priors) -> None:
    assert list(priors.actions) == sorted(ACTIONS)
    mu = resample_phases(12)
    for name, a in priors.actions.items():
        assert a.n_executions == 9 and a.n_estimated_key_frames == 0
        assert a.model.n_components == 2 and a.model.n_frames == 12
        # mean of 9 latent draws: within a few sigma of the zero-latent curve
        assert np.max(np.abs(a.model.mean - _motion(name, mu, np.zeros(2)))) < 0.15
        assert a.em["converged"]
        assert a.em["loglik"] == pytest.approx(a.em["loglik_closed_form"], rel=1e-9)
        assert np.sum(a.explained_variance_ratio) > 0.95
    held_out = _recording(99)
    for ex in held_out.info.executions:
        y = held_out.poses[ex.start : ex.end + 1, 7:]
        assert classify(priors.models(), y)[0] == ex.action


def test_round_trip(tmp_path: Path, priors) -> None:
    path = tmp_path / "p.npz"
    save_priors(path, priors)
    back = load_priors(path)
    assert list(back.actions) == list(priors.actions)
    for name, a in priors.actions.items():
        b = back.actions[name]
        assert np.array_equal(a.model.mean, b.model.mean)
        assert np.array_equal(a.model.eigenposes, b.model.eigenposes)
        assert a.model.sigma2 == b.model.sigma2
        assert np.array_equal(a.explained_variance, b.explained_variance)
        assert (a.n_executions, a.em, a.total_variance) == (b.n_executions, b.em, b.total_variance)
    assert back.training == priors.training and back.code_version == {"handreplay": "test"}
    assert back.n_frames == 12 and back.key_phases == (0.0, 0.5, 1.0)
    assert back.settings == priors.settings
    assert back.pose is not None and priors.pose is not None
    for key in ("mean", "W", "change_cov", "global_change_cov", "global_accel_cov"):
        assert np.array_equal(getattr(back.pose, key), getattr(priors.pose, key))
    assert back.pose.sigma2 == priors.pose.sigma2 and back.pose.heldout_loglik == priors.pose.heldout_loglik
    assert back.calibration == priors.calibration
    assert priors_bytes(back) == path.read_bytes()


def test_pose_prior_is_learnt_from_every_frame_and_calibrated_leaving_a_subject_out(priors) -> None:
    """The pooled PPCA's q is the best held-out one; its covariance describes all training frames."""
    pose = priors.pose
    assert pose.heldout_loglik and pose.n_components == max(pose.heldout_loglik, key=pose.heldout_loglik.get)
    frames = np.concatenate([s.recording.poses[:, 7:] for s in _sources()])
    np.testing.assert_allclose(pose.mean, frames.mean(0), atol=1e-12)
    np.testing.assert_allclose(np.trace(pose.cov), np.trace(np.cov(frames.T, bias=True)), rtol=1e-9)
    cal = priors.calibration
    assert set(cal["pooled"]) == set(cal["actions"]) == {"s1", "s2", "s3"}
    assert all(0.2 < v < 5.0 for v in cal["pooled"].values())
    prior = priors.pose_prior()
    assert prior.angles.dim == 20


def test_identical_inputs_give_identical_bytes_in_any_order(tmp_path: Path) -> None:
    a = train_priors(_sources((1, 2, 3)), n_components=2)
    b = train_priors(_sources((3, 1, 2)), n_components=2)
    save_priors(tmp_path / "a.npz", a)
    save_priors(tmp_path / "b.npz", b)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    c = train_priors(_sources((1, 2, 3)), n_components=2, seed=1)
    # another EM start reaches the same ML model, but the bytes record the seed
    assert priors_bytes(c) != priors_bytes(a)
    for name in a.actions:
        Ca = a.actions[name].model.W @ a.actions[name].model.W.T
        Cc = c.actions[name].model.W @ c.actions[name].model.W.T
        assert np.allclose(Ca, Cc, atol=1e-6 * np.abs(Ca).max())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "b.npz"]  # no temporary files left


def test_file_is_a_plain_npz_without_pickles(tmp_path: Path, priors) -> None:
    path = tmp_path / "p.npz"
    save_priors(path, priors)
    with zipfile.ZipFile(path) as z:
        assert all(info.date_time == (1980, 1, 1, 0, 0, 0) for info in z.infolist())
    with np.load(path, allow_pickle=False) as npz:
        assert all(npz[k].dtype != object for k in npz.files)
        meta = json.loads(str(npz["metadata"]))
    assert meta["format"] == FORMAT_NAME
    assert [t["sha256"] for t in meta["training"]] == sorted(t["sha256"] for t in meta["training"])


def test_save_refuses_to_overwrite(tmp_path: Path, priors) -> None:
    path = tmp_path / "p.npz"
    path.write_bytes(b"keep")
    with pytest.raises(InputError, match="exists"):
        save_priors(path, priors)
    assert path.read_bytes() == b"keep"
    save_priors(path, priors, overwrite=True)
    assert load_priors(path).actions.keys() == priors.actions.keys()
    with pytest.raises(InputError, match="does not exist"):
        save_priors(tmp_path / "missing" / "p.npz", priors)


def _rewrite(path: Path, change) -> None:
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    meta = json.loads(str(arrays["metadata"]))
    change(arrays, meta)
    arrays["metadata"] = np.array(json.dumps(meta))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path.write_bytes(buf.getvalue())


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: p.unlink(), "no such priors file"),
        (lambda p: p.write_text("hello"), "not a priors file"),
        (lambda p: p.write_bytes(p.read_bytes()[:200]), "not a readable priors file"),
        (lambda p: np.save(p.open("wb"), np.zeros(3)), "bare .npy"),
        (lambda p: np.savez(p.open("wb"), metadata=np.array([{"a": 1}], dtype=object)), "never unpickled"),
        (lambda p: np.savez(p.open("wb"), x=np.zeros(2)), "no metadata"),
        (lambda p: _rewrite(p, lambda a, m: m.update(format="other")), "format"),
        (lambda p: _rewrite(p, lambda a, m: m.update(version=99)), "version 99"),
        (lambda p: _rewrite(p, lambda a, m: a.pop("action0_mean")), "missing array 'action0_mean'"),
        (lambda p: _rewrite(p, lambda a, m: a.update(action1_eigenposes=np.zeros((3, 12, 20)))), "shape"),
        (lambda p: _rewrite(p, lambda a, m: a.update(action0_mean=np.full((12, 20), np.nan))), "NaN"),
        (lambda p: _rewrite(p, lambda a, m: m["actions"][0].update(sigma2=-1.0)), "sigma2"),
        (lambda p: _rewrite(p, lambda a, m: m.pop("n_frames")), "malformed"),
        (lambda p: _rewrite(p, lambda a, m: m.update(actions=[])), "no actions"),
        (lambda p: _rewrite(p, lambda a, m: m.update(version=1)), "version 1 holds no pose prior.*replay train"),
        (lambda p: _rewrite(p, lambda a, m: a.pop("pose_W")), "missing array 'pose_W'"),
        (lambda p: _rewrite(p, lambda a, m: a.update(pose_change_cov=-np.eye(20))), "pose prior: change_cov"),
        (lambda p: _rewrite(p, lambda a, m: m["pose_prior"].update(sigma2=0.0)), "pose prior: sigma2"),
    ],
)
def test_bad_files_give_input_errors(tmp_path: Path, priors, damage, message: str) -> None:
    path = tmp_path / "p.npz"
    save_priors(path, priors)
    damage(path)
    with pytest.raises(InputError, match=message) as info:
        load_priors(path)
    assert str(path) in str(info.value)


def test_executions_from_label_runs_get_estimated_key_frames() -> None:
    p = train_priors(_sources(annotate=False), n_components=2)
    for name, a in p.actions.items():
        assert a.n_executions == 9 and a.n_estimated_key_frames == 9
        assert np.max(np.abs(a.model.mean - _motion(name, resample_phases(12), np.zeros(2)))) < 0.2


def test_variance_chooses_components() -> None:
    p = train_priors(_sources(), variance=0.5)
    assert all(1 <= a.model.n_components <= 2 for a in p.actions.values())
    assert all(np.sum(a.explained_variance_ratio) >= 0.5 for a in p.actions.values())
    assert p.settings["variance"] == 0.5 and p.settings["n_components"] is None


@pytest.mark.parametrize(
    "sources, kwargs, message",
    [
        (lambda: _sources(poses=False), {"n_components": 2}, "no ground-truth poses"),
        (lambda: _sources((1,), executions_per_action=2), {"n_components": 1}, "needs at least 3"),
        (lambda: _sources(), {"n_components": 8}, "needs at least 10"),
        (lambda: _sources(), {"n_components": 2, "variance": 0.9}, "exactly one"),
        (list, {"n_components": 2}, "no training recordings"),
        (lambda: _sources(), {"n_components": 2, "n_frames": 1}, "--frames"),
    ],
)
def test_training_errors(sources, kwargs, message: str) -> None:
    with pytest.raises(InputError, match=message):
        train_priors(sources(), **kwargs)


def test_no_executions_is_an_error() -> None:
    rec = _recording(1, annotate=False)
    rec.labels = [FREE_LABEL] * rec.n_frames
    with pytest.raises(InputError, match="no executions"):
        train_priors([TrainingSource("r", "0" * 64, rec)], n_components=1)


def test_sha256_file(tmp_path: Path) -> None:
    path = tmp_path / "x.bin"
    path.write_bytes(b"abc")
    assert sha256_file(path) == hashlib.sha256(b"abc").hexdigest()
    with pytest.raises(InputError):
        sha256_file(tmp_path / "missing")


def test_summary_lists_the_first_training_recordings(priors) -> None:
    import dataclasses

    from handreplay.formats.priors_file import summary_lines

    many = dataclasses.replace(priors, training=[
        {"name": f"r{i}.mcap", "sha256": f"{i:064x}", "subject": "s", "executions": 1} for i in range(700)
    ])
    short = summary_lines(many, max_training=5)
    assert "training set: 700 recording(s)" in short
    assert sum(".mcap" in line for line in short) == 5 and short[-1] == "  ... 695 more"
    assert sum(".mcap" in line for line in summary_lines(many)) == 700


def test_finger_slice_follows_the_pose_layout() -> None:
    from handreplay.formats.priors_file import FINGER_SLICE
    from handreplay.tracking.hand_model import N_FINGER_ANGLES, POSE_NAMES

    names = POSE_NAMES[FINGER_SLICE]
    assert len(names) == N_FINGER_ANGLES and names[0].startswith("thumb") and names[-1].startswith("little")


def test_summary_lists_the_training_recordings_by_path(priors) -> None:
    import dataclasses

    from handreplay.formats.priors_file import summary_lines

    shuffled = dataclasses.replace(priors, training=[
        {"name": "b.mcap", "sha256": "0" * 64, "subject": "s", "executions": 1,
         "dataset": {"version": "v" * 64, "path": "train/b.mcap"}},
        {"name": "a.mcap", "sha256": "f" * 64, "subject": "s", "executions": 1, "dataset": None},
        {"name": "c.mcap", "sha256": "1" * 64, "subject": "s", "executions": 1,
         "dataset": {"version": "v" * 64, "path": "train/c.mcap"}},
    ])
    listed = [line.split()[0] for line in summary_lines(shuffled) if ".mcap" in line]
    assert listed == ["a.mcap", "train/b.mcap", "train/c.mcap"]
