"""Training from recordings: action priors (thesis ch. 4: one phase-indexed PPCA motion model per
action, the pose prior from every training frame, and their leave-one-subject-out calibration), and
the shape model with its finger prior (``train_shape_model``: from the ``/hand/shape`` of recordings,
the calibrated shapes of imported DexYCB sequences and the synthetic subjects' own shapes).

What the files hold and how they are written and read: ``formats.priors_file``, ``formats.shape_file``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common.errors import InputError
from handreplay.common.hashing import sha256_file
from handreplay.formats.priors_file import FINGER_SLICE, KEY_RULE_GIVEN, MAX_ACTIONS, N_ANGLES, ActionPrior, Priors
from handreplay.formats.recording import FREE_LABEL, Recording, shape_is_ground_truth
from handreplay.formats.shape_file import ShapeModelFile
from handreplay.replay.defaults import MAX_FRAMES
from handreplay.replay.runner import check_seed
from handreplay.tracking.alignment import DEFAULT_KEY_PHASES, DEFAULT_N_FRAMES, align_executions, frame_phases
from handreplay.tracking.finger_prior import FingerPrior
from handreplay.tracking.hand_model import HandShape
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import LearntPrior, learn_pose_prior, mahalanobis_per_dim
from handreplay.tracking.ppca import PPCA, components_for_variance, max_components, mean_loglik, ppca_ml
from handreplay.tracking.shape_model import ShapeModel


@dataclass(frozen=True)
class TrainingSource:
    """One training recording and its identity."""

    name: str
    sha256: str
    recording: Recording
    dataset: dict[str, Any] | None = None
    """``{"version", "path"}`` when a committed dataset version holds this file as it is."""


def executions_of(recording: Recording, name: str = "recording") -> list[tuple[str, np.ndarray, tuple[int, int, int] | None]]:
    """(action, finger angles (T_i, 20), key frames relative to the start or None) per execution.

    From ``info.executions``; a recording without them but with per-frame labels gives one
    execution per run of equal non-free labels, without key frames (they are estimated).
    """
    if recording.poses is None:
        raise InputError("has no ground-truth poses (/gt/pose): cannot train priors from it", name)
    angles = np.asarray(recording.poses, dtype=float)[:, FINGER_SLICE]
    out: list[tuple[str, np.ndarray, tuple[int, int, int] | None]] = []
    if recording.info.executions:
        for ex in recording.info.executions:
            if not 0 <= ex.start <= ex.middle <= ex.end < len(angles):
                raise InputError(f"execution of {ex.action!r} at frames {ex.start}, {ex.middle}, {ex.end} is not "
                                 f"ordered within the recording's frames 0..{len(angles) - 1}", name)
            if ex.end - ex.start < 1:
                raise InputError(f"execution of {ex.action!r} at frames {ex.start}..{ex.end} has fewer than 2 frames", name)
            out.append((ex.action, angles[ex.start : ex.end + 1], (0, ex.middle - ex.start, ex.end - ex.start)))
        return out
    labels = recording.labels or []
    start = 0
    for i in range(1, len(labels) + 1):
        if i == len(labels) or labels[i] != labels[start]:
            if labels[start] != FREE_LABEL and i - start >= 2:
                out.append((labels[start], angles[start:i], None))
            start = i
    return out


def check_training_settings(*, n_components: int | None, variance: float | None, n_frames: int, seed: int,
                            max_iter: int) -> None:
    """InputError for settings ``train_priors`` cannot use; callers run it before reading any data."""
    if (n_components is None) == (variance is None):
        raise InputError("give exactly one of --components and --variance")
    if n_components is not None and n_components < 1:
        raise InputError(f"--components must be at least 1, got {n_components}")
    if variance is not None and not 0.0 < variance <= 1.0:
        raise InputError(f"--variance must be in (0, 1], got {variance}")
    if not 2 <= n_frames <= MAX_FRAMES:
        raise InputError(f"--frames must be in 2..{MAX_FRAMES}, got {n_frames}")
    if seed < 0:
        raise InputError(f"--seed must be at least 0, got {seed}")
    check_seed(seed)
    if max_iter < 1:
        raise InputError(f"--max-iter must be at least 1, got {max_iter}")


def train_priors(
    sources: Sequence[TrainingSource],
    *,
    n_components: int | None = None,
    variance: float | None = None,
    n_frames: int = DEFAULT_N_FRAMES,
    seed: int = 0,
    code_version: Mapping[str, Any] | None = None,
    max_iter: int = 1000,
    tol: float = 1e-9,
    algorithm: str = "px-em",
) -> Priors:
    """One motion model per action label found in ``sources`` (thesis ch. 4).

    Sources are used in sha256 order (then by name), so the result does not depend on the
    order or the paths the recordings were given in. q is capped at n_executions - 2, below
    which PPCA has no noise left. Each action's EM is seeded with ``seed`` and the action's index.

    Parameters
    ----------
    sources : sequence of TrainingSource
        Training recordings with ground-truth poses and their identity (name, sha256).
    n_components : int, optional
        Latent dimensions q per action.
    variance : float, optional
        Instead: the smallest q explaining this fraction of each action's aligned variance.
    n_frames : int
        Aligned frames per execution.
    seed : int
        Seed of the EM initialisation.
    code_version : mapping, optional
        Recorded in the priors' lineage.
    max_iter : int
        Most EM iterations per action.
    tol : float
        EM stops when the log-likelihood gains less than this.
    algorithm : str
        ``"px-em"`` (parameter-expanded EM) or ``"em"`` (the thesis's plain EM).

    Returns
    -------
    Priors
        Save with ``save_priors``; ``models()`` for ``make_tracker``.

    See Also
    --------
    handreplay.replay.pipeline.train : the same from recording files (``replay train``).
    """
    check_training_settings(n_components=n_components, variance=variance, n_frames=n_frames, seed=seed,
                            max_iter=max_iter)
    if not sources:
        raise InputError("no training recordings given")
    ordered = sorted(sources, key=lambda s: (s.sha256, s.name))
    per_action: dict[str, list[tuple[np.ndarray, tuple[int, int, int] | None]]] = {}
    subject_of: dict[str, list[str]] = {}
    training: list[dict[str, Any]] = []
    for src in ordered:
        found = executions_of(src.recording, src.name)
        for action, angles, keys in found:
            if action not in per_action and len(per_action) == MAX_ACTIONS:
                # The priors reader refuses such a file: say so now, not after the training is written.
                raise InputError(f"action {action!r} is the {MAX_ACTIONS + 1}st the training recordings hold; "
                                 f"a priors file holds at most {MAX_ACTIONS} (a free hand enters each with "
                                 "probability 0.02 in pf, and those must sum to at most 1): train on fewer "
                                 "actions", src.name)
            per_action.setdefault(action, []).append((angles, keys))
            subject_of.setdefault(action, []).append(_group(src))
        training.append({
            "name": src.name,
            "sha256": src.sha256,
            "subject": src.recording.info.subject,
            "executions": len(found),
            "dataset": src.dataset,
        })
    if not per_action:
        raise InputError("the training recordings contain no executions of any action")
    actions: dict[str, ActionPrior] = {}
    for index, name in enumerate(sorted(per_action)):
        items = per_action[name]
        N = len(items)
        if N < 3:
            raise InputError(f"action {name!r} has {N} execution(s); PPCA needs at least 3")
        alignment = align_executions([a for a, _ in items], [k for _, k in items], n_frames=n_frames)
        X = alignment.aligned.reshape(N, -1)
        q_cap = max_components(N, X.shape[1])
        if n_components is not None:
            if n_components > q_cap:
                raise InputError(
                    f"action {name!r} has {N} executions: --components {n_components} needs at least {n_components + 2}"
                )
            q = n_components
        else:
            assert variance is not None
            q = components_for_variance(X, variance)
        fit = PPCA(q, max_iter=max_iter, tol=tol, algorithm=algorithm, init="random",  # type: ignore[arg-type]
                   random_state=np.random.default_rng([seed, index])).fit(X)
        ml = ppca_ml(X, q)
        model = MotionModel.from_ppca(fit.mean_, fit.W_, fit.sigma2_, n_frames, name)
        actions[name] = ActionPrior(
            name=name,
            model=model,
            explained_variance=fit.explained_variance_,
            total_variance=fit.total_variance_,
            n_executions=N,
            n_estimated_key_frames=int(alignment.estimated.sum()),
            em={
                "algorithm": algorithm,
                "n_iter": fit.n_iter_,
                "converged": bool(fit.converged_),
                "loglik": float(fit.loglik_[-1]),
                "loglik_closed_form": mean_loglik(X, ml.W, ml.sigma2),
                "sigma2_closed_form": ml.sigma2,
            },
        )
    pose = _learn_pose(ordered)
    calibration = _calibration(ordered, pose, per_action, subject_of, actions, n_frames)
    settings = {
        "n_components": n_components,
        "variance": variance,
        "seed": seed,
        "max_iter": max_iter,
        "tol": tol,
        "tol_kind": "W",
        "init": "random",
        "algorithm": algorithm,
        "angles": "pose[7:27] (20 finger angles, radians)",
    }
    return Priors(actions=actions, n_frames=n_frames, key_phases=DEFAULT_KEY_PHASES, key_rule=KEY_RULE_GIVEN,
                  settings=settings, training=training, code_version=dict(code_version or {}), pose=pose,
                  calibration=calibration)


def _group(src: TrainingSource) -> str:
    """The leave-one-out group of a training recording: its subject, else the recording itself."""
    subject = src.recording.info.subject
    return subject if subject and subject != "unknown" else src.sha256


def _learn_pose(ordered: Sequence[TrainingSource]) -> LearntPrior:
    """The pose prior from every frame of every training recording (q by leave-one-subject-out)."""
    seqs = [np.asarray(s.recording.poses, dtype=float) for s in ordered if s.recording.poses is not None
            and len(s.recording.poses) >= 3]
    groups = [_group(s) for s in ordered if s.recording.poses is not None and len(s.recording.poses) >= 3]
    if not seqs:
        raise InputError("the training recordings hold no pose sequence of 3 frames or more")
    try:
        return learn_pose_prior(seqs, groups)
    except ValueError as error:
        raise InputError(f"cannot learn the pose prior: {error}") from None


def _calibration(ordered: Sequence[TrainingSource], pose: LearntPrior,
                 per_action: Mapping[str, list[tuple[np.ndarray, tuple[int, int, int] | None]]],
                 subject_of: Mapping[str, list[str]], actions: Mapping[str, ActionPrior], n_frames: int
                 ) -> dict[str, Any]:
    """Mahalanobis distance per dimension of each held-out subject's frames, leaving it out of training.

    ``pooled``: every frame of the subject under the pooled prior refitted without it (same q).
    ``actions``: each execution's frames, at their phases (from its key frames), under the
    action's PPCA marginal N(m(mu), B(mu) B(mu)^T + sigma2 I) refitted (closed form, same q)
    without the subject. Per held-out subject, then the mean over subjects. Empty with one subject.
    """
    groups = sorted({_group(s) for s in ordered})
    if len(groups) < 2:
        return {}
    pooled: dict[str, float] = {}
    for g in groups:
        rest = [s for s in ordered if _group(s) != g and s.recording.poses is not None and len(s.recording.poses) >= 3]
        held = [s for s in ordered if _group(s) == g and s.recording.poses is not None]
        if not rest or not held:
            continue
        fold = learn_pose_prior([np.asarray(s.recording.poses, dtype=float) for s in rest], [_group(s) for s in rest],
                                n_components=pose.n_components)
        X = np.concatenate([np.asarray(s.recording.poses, dtype=float)[:, FINGER_SLICE] for s in held])
        pooled[g] = float(np.mean(mahalanobis_per_dim(X, fold.mean, fold.cov)))
    per_subject: dict[str, list[float]] = {}
    for name, items in per_action.items():
        subjects = np.array(subject_of[name])
        q = actions[name].model.n_components
        alignment = align_executions([a for a, _ in items], [k for _, k in items], n_frames=n_frames)
        for g in groups:
            train_rows = np.flatnonzero(subjects != g)
            held_rows = np.flatnonzero(subjects == g)
            if not held_rows.size or train_rows.size < q + 2:
                continue
            ml = ppca_ml(alignment.aligned[train_rows].reshape(train_rows.size, -1), q)
            model = MotionModel.from_ppca(ml.mean, ml.W, max(ml.sigma2, 1e-12), n_frames, name)
            for i in held_rows.tolist():
                mu = frame_phases(len(items[i][0]), alignment.key_frames[i])
                m, B = model.basis(mu)
                C = B @ np.swapaxes(B, 1, 2) + model.sigma2 * np.eye(N_ANGLES)
                per_subject.setdefault(g, []).extend(mahalanobis_per_dim(items[i][0], m, C).tolist())
    action_cal = {g: float(np.mean(v)) for g, v in per_subject.items()}
    return {
        "method": "leave one subject out: Mahalanobis distance per dimension of the held-out subject's frames",
        "pooled": pooled,
        "actions": action_cal,
    }


# --- the shape model -----------------------------------------------------------------------


@dataclass(frozen=True)
class ShapeSource:
    """One training shape and where it came from; ``angles`` (T, 20) its ground-truth finger angles, if any."""

    name: str
    sha256: str
    subject: str
    source: str
    shape: HandShape
    angles: np.ndarray | None = None



def train_shape_model(sources: Sequence[ShapeSource], *, n_components: int, code_version: dict[str, Any],
                      min_log_size_std: float = 0.05, size_from: Sequence[str] | None = None,
                      residual: bool = False) -> ShapeModelFile:
    """Fit a ``ShapeModel`` to the sources' shapes, every subject weighing the same; ``InputError`` on bad settings.

    ``size_from``: the recording sources (``SequenceInfo.source``, e.g. ``dexycb``) whose hand lengths make
    the size prior (default: all). ``residual``: complete the components with the held-out residual
    (``ShapeModel(residual=True)``; needs 3 subjects or more)."""
    if len(sources) < 2:
        raise InputError(f"a shape model needs at least 2 training shapes, got {len(sources)}")
    subjects = len({s.subject for s in sources})
    mask = None if not size_from else [s.source in size_from for s in sources]
    if mask is not None and not any(mask):
        raise InputError(f"no training recording comes from {', '.join(size_from or ())} (--size-from)")
    try:
        model = ShapeModel(n_components, min_log_size_std=min_log_size_std, residual=residual).fit(
            [s.shape for s in sources], [s.subject for s in sources], size_from=mask)
    except ValueError as error:
        raise InputError(f"cannot train the shape model: {error} ({len(sources)} shapes of {subjects} subjects)") from None
    angles = [s.angles for s in sources if s.angles is not None]
    try:
        prior = FingerPrior().fit(np.concatenate(angles)) if angles else None
    except ValueError as error:
        raise InputError(f"cannot train the finger prior: {error}") from None
    training = [{"name": s.name, "sha256": s.sha256, "subject": s.subject, "source": s.source,
                 "hand_length_mm": round(1000.0 * s.shape.hand_length(), 3),
                 "pose_frames": 0 if s.angles is None else int(len(s.angles))} for s in sources]
    return ShapeModelFile(model, prior, training, dict(code_version), None if not size_from else sorted(size_from))


def read_shape_sources(paths: Sequence[Path], notes: list[str],
                       progress: Callable[[int], None] | None = None) -> list[ShapeSource]:
    """The ground-truth shape (and finger angles, where the recording has poses) of each recording, each
    distinct content once; recordings whose shape is the default placeholder are skipped with a note
    (they say nothing about hands)."""
    from handreplay.formats.recording_io import read_recording

    seen: dict[str, Path] = {}
    out = []
    for path in paths:
        digest = sha256_file(path)
        if digest in seen:
            notes.append(f"skipping duplicate {path} (same content as {seen[digest]})")
        else:
            seen[digest] = path
            rec = read_recording(path)
            if shape_is_ground_truth(rec.info, rec.shape):
                angles = None if rec.poses is None else np.asarray(rec.poses[:, 7:], dtype=float)
                out.append(ShapeSource(path.name, digest, rec.info.subject, rec.info.source, rec.shape, angles))
            else:
                notes.append(f"skipping {path}: its hand shape is the default placeholder, not a measured one")
        if progress is not None:
            progress(1)
    return out
