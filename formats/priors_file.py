"""The action-priors file (``.npz``, no pickles): what it holds, writing, reading and checking it.

Training, which makes one from recordings, is ``replay.training``.

A priors file holds one phase-indexed PPCA motion model per action label
(``tracking.motion_model.MotionModel``), the pose prior learnt from every training frame
(``tracking.pose_prior``: a PPCA of the 20 angles pooled over all frames, its latent
dimension chosen by held-out log-likelihood leaving one subject out, and the covariances of
the frame-to-frame changes of the angles and of the global pose), the leave-one-subject-out
calibration of both (Mahalanobis distance per dimension), and how it was made: alignment
settings, latent dimensions, explained variance, EM diagnostics, the sha256 of every
training recording and the dataset version it belongs to (``recorder.dataset``; null
outside a committed dataset), and the code version.

File layout: a zip archive in numpy's ``.npz`` layout, readable with
``numpy.load(path, allow_pickle=False)``. ``metadata`` is a 0-d unicode array holding
JSON (format name and version, settings, training set, per-action scalars); per action
``i`` (in metadata order) the float64 arrays ``action{i}_mean`` (n_frames, 20),
``action{i}_eigenposes`` (q, n_frames, 20) and ``action{i}_explained_variance`` (q,); the
pose prior's ``pose_mean`` (20,), ``pose_W`` (20, q), ``pose_change_cov`` (20, 20),
``pose_global_change_cov`` and ``pose_global_accel_cov`` (6, 6), with its sigma2, q, held-out
log-likelihoods and calibration under ``pose_prior`` in the metadata (format version 2;
version 1 files, without the pose prior, are refused with a line saying how to rebuild).
The archive is written member by member with a fixed timestamp and permissions, in a
fixed order, so identical priors give identical bytes; writing goes through a temporary
file in the same directory and ``os.replace``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handreplay.common import json_limits
from handreplay.common.errors import InputError
from handreplay.common.npz import NpzArchive, npz_bytes, write_npz
from handreplay.formats.model_check import ModelCheck
from handreplay.tracking.alignment import DEFAULT_KEY_PHASES, DEFAULT_N_FRAMES
from handreplay.tracking.hand_model import N_FINGER_ANGLES, N_POSE
from handreplay.tracking.motion_model import MotionModel
from handreplay.tracking.pose_prior import LearntPrior, PosePrior
from handreplay.tracking.tracker import MODEL_FREE

FORMAT_NAME = "handreplay.priors"
FORMAT_VERSION = 2
MAX_ACTIONS = 50
"""Most actions a priors file may hold: a free particle of ``pf`` enters each action with ``p_enter``
(0.02), and those chances must sum to at most 1 (a file of 256 actions was read, then refused by
the tracker without naming the file)."""
"""2: adds the pose prior (pooled PPCA of every training frame's angles, change covariances,
calibration); version 1 files (action models only) are refused with a line saying how to rebuild."""
FINGER_SLICE = slice(N_POSE - N_FINGER_ANGLES, N_POSE)
"""The 20 finger angles of a 27-parameter pose (after translation and quaternion): the only part the priors model."""
N_ANGLES = N_FINGER_ANGLES
KEY_RULE_GIVEN = "given key frames; missing ones by DTW to the mean of the annotated executions"


@dataclass(frozen=True)
class ActionPrior:
    """One action's model and its training diagnostics."""

    name: str
    model: MotionModel
    explained_variance: np.ndarray
    """(q,) data variance (rad^2, summed over the 240 aligned values) along each latent axis."""
    total_variance: float
    """Total data variance tr(S) of the aligned executions."""
    n_executions: int
    n_estimated_key_frames: int
    """Executions whose key frames came from DTW (``tracking.alignment.align_executions``)."""
    em: dict[str, Any] = field(default_factory=dict)
    """EM diagnostics: iterations, converged, final mean log-likelihood, closed-form ML one."""

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        return self.explained_variance / self.total_variance


@dataclass(frozen=True)
class Priors:
    """All action priors of one file."""

    actions: dict[str, ActionPrior]
    n_frames: int = DEFAULT_N_FRAMES
    key_phases: tuple[float, ...] = DEFAULT_KEY_PHASES
    key_rule: str = KEY_RULE_GIVEN
    settings: dict[str, Any] = field(default_factory=dict)
    """Training settings (components or variance, seed, EM settings)."""
    training: list[dict[str, Any]] = field(default_factory=list)
    """One entry per training recording: name, sha256, subject, executions used, and ``dataset``:
    ``{"version", "path"}`` of the committed dataset version holding exactly these bytes, or None
    (files written before lineage lack the key)."""
    code_version: dict[str, Any] = field(default_factory=dict)
    pose: LearntPrior | None = None
    """The pose prior learnt from every training frame (``tracking.pose_prior``)."""
    calibration: dict[str, Any] = field(default_factory=dict)
    """Leave-one-subject-out Mahalanobis distance per dimension of held-out frames under the pooled
    prior (``pooled``) and under each action's per-phase marginal (``actions``): 1 when calibrated."""

    def models(self) -> dict[str, MotionModel]:
        return {name: a.model for name, a in self.actions.items()}

    def pose_prior(self) -> PosePrior | None:
        """The filter's prior (``make_tracker(pose_prior=...)``); None for priors without one."""
        return self.pose.pose_prior() if self.pose is not None else None



def priors_bytes(priors: Priors) -> bytes:
    """The file's bytes (deterministic)."""
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "n_frames": priors.n_frames,
        "n_angles": N_ANGLES,
        "key_phases": list(priors.key_phases),
        "key_rule": priors.key_rule,
        "settings": priors.settings,
        "training": priors.training,
        "code_version": priors.code_version,
        "actions": [
            {
                "name": a.name,
                "n_components": a.model.n_components,
                "sigma2": a.model.sigma2,
                "total_variance": a.total_variance,
                "n_executions": a.n_executions,
                "n_estimated_key_frames": a.n_estimated_key_frames,
                "em": a.em,
            }
            for a in priors.actions.values()
        ],
    }
    pose = priors.pose
    if pose is None:
        raise ValueError("priors without a pose prior cannot be written in format 2")
    meta["pose_prior"] = {
        "n_components": pose.n_components,
        "sigma2": pose.sigma2,
        "heldout_loglik": {str(q): v for q, v in sorted(pose.heldout_loglik.items())},
        "calibration": priors.calibration,
    }
    arrays: list[tuple[str, np.ndarray]] = [
        ("pose_mean", np.ascontiguousarray(pose.mean, dtype="<f8")),
        ("pose_W", np.ascontiguousarray(pose.W, dtype="<f8")),
        ("pose_change_cov", np.ascontiguousarray(pose.change_cov, dtype="<f8")),
        ("pose_global_change_cov", np.ascontiguousarray(pose.global_change_cov, dtype="<f8")),
        ("pose_global_accel_cov", np.ascontiguousarray(pose.global_accel_cov, dtype="<f8")),
    ]
    for i, a in enumerate(priors.actions.values()):
        arrays += [
            (f"action{i}_mean", np.ascontiguousarray(a.model.mean, dtype="<f8")),
            (f"action{i}_eigenposes", np.ascontiguousarray(a.model.eigenposes, dtype="<f8")),
            (f"action{i}_explained_variance", np.ascontiguousarray(a.explained_variance, dtype="<f8")),
        ]
    return npz_bytes(meta, arrays)


def save_priors(path: str | os.PathLike[str], priors: Priors, *, overwrite: bool = False) -> None:
    """Write ``priors`` atomically (identical priors give identical bytes).

    Parameters
    ----------
    path : path
        The .npz file to write.
    priors : Priors
        What ``train_priors`` returned.
    overwrite : bool
        Replace an existing file.

    Raises
    ------
    InputError
        If ``path`` exists and not ``overwrite``, or cannot be written.
    """
    write_npz(path, priors_bytes(priors), what="priors file", overwrite=overwrite)


def load_priors(path: str | os.PathLike[str]) -> Priors:
    """Read and validate a priors file.

    Parameters
    ----------
    path : path
        A priors .npz written by ``save_priors`` (``replay train``).

    Returns
    -------
    Priors
        One PPCA motion model per action; ``models()`` gives what ``make_tracker`` takes.

    Raises
    ------
    InputError
        For every problem (missing, not an .npz, pickled data, wrong arrays), naming the file. Only
        the members the format names are read, each checked before it is (``common.npz``).
    """
    path = Path(path)
    with NpzArchive(path, what="priors file") as arrays:
        return _parse(arrays, path)




def _parse(arrays: Mapping[str, np.ndarray], path: Path) -> Priors:
    """The priors of an archive, every value checked (``formats.model_check``): types of the metadata, shapes,
    finite and bounded arrays, noise variances above ``model_check.SIGMA2_FLOOR``, covariances symmetric positive
    definite; each problem an ``InputError`` naming the file."""
    if "metadata" not in arrays:
        raise InputError("not a priors file (no metadata entry)", path)
    raw = arrays["metadata"]
    if raw.dtype.kind != "U" or raw.shape != ():
        raise InputError("metadata entry is not a JSON string", path)
    meta = json_limits.loads(str(raw), "metadata", path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise InputError(f"not a priors file (format is not {FORMAT_NAME!r})", path)
    version = meta.get("version")
    if version == 1:
        raise InputError(f"priors format version 1 holds no pose prior (this code reads version {FORMAT_VERSION}); "
                         "retrain it with `replay train RECORDINGS --out FILE`", path)
    if version != FORMAT_VERSION:
        raise InputError(f"priors format version {version!r} is not supported (this code reads {FORMAT_VERSION})", path)
    c = ModelCheck(path)
    n_frames = c.integer(meta, "n_frames", low=2)
    n_angles = c.integer(meta, "n_angles", low=N_ANGLES, high=N_ANGLES)
    key_phases = tuple(c.number(p, f"key_phases[{i}]", 0.0, 1.0)
                       for i, p in enumerate(c.typed(meta, "key_phases", list)))
    entries = c.typed(meta, "actions", list)
    if len(entries) > MAX_ACTIONS:
        raise InputError(f"{len(entries)} actions; at most {MAX_ACTIONS} (a free hand enters each with "
                         f"probability 0.02 in pf, and those must sum to at most 1)", path)
    actions: dict[str, ActionPrior] = {}
    for i, entry in enumerate(entries):
        where = f"actions[{i}]"
        entry = c.typed({where: entry}, where, dict)
        name = c.typed(entry, "name", str, where)
        q = c.integer(entry, "n_components", low=0, high=n_frames * n_angles, where=where)
        mean = c.array(arrays, f"action{i}_mean", (n_frames, n_angles))
        eig = c.array(arrays, f"action{i}_eigenposes", (q, n_frames, n_angles))
        ev = c.array(arrays, f"action{i}_explained_variance", (q,))
        if name in actions:
            raise InputError(f"action {name!r} appears twice", path)
        if name == MODEL_FREE:
            raise InputError(f"an action may not be called {MODEL_FREE!r} (the name of the free hand, "
                             "the model without an action)", path)
        sigma2 = c.sigma2(entry, where)
        try:
            model = MotionModel(mean, eig, sigma2, name)
        except ValueError as error:
            raise InputError(f"action {name!r}: {error}", path) from None
        em = c.typed(entry, "em", dict, where, default={})
        for key in ("loglik", "loglik_closed_form"):
            if key in em:
                c.number(em[key], f"{where}.em.{key}")
        if "n_iter" in em:
            c.integer(em, "n_iter", low=0, where=f"{where}.em")
        if "converged" in em:
            c.typed(em, "converged", bool, f"{where}.em")
        actions[name] = ActionPrior(
            name=name,
            model=model,
            explained_variance=ev,
            total_variance=c.number(c.typed(entry, "total_variance", (int, float), where), f"{where}.total_variance",
                                    0.0, None),
            n_executions=c.integer(entry, "n_executions", low=0, where=where),
            n_estimated_key_frames=c.integer(entry, "n_estimated_key_frames", low=0, where=where),
            em=dict(em),
        )
    pose = _parse_pose(arrays, meta, c)
    prior_meta = c.typed(meta, "pose_prior", dict)
    calibration = c.typed(prior_meta, "calibration", dict, "pose_prior", default={})
    for key in ("pooled", "actions"):
        values = c.typed(calibration, key, dict, "pose_prior.calibration", default={})
        for k, v in values.items():
            c.number(v, f"pose_prior.calibration.{key}.{str(k)[:40]}")
    training = c.typed(meta, "training", list, default=[])
    for i, t in enumerate(training):
        c.typed({f"training[{i}]": t}, f"training[{i}]", dict)
    priors = Priors(
        actions=actions,
        n_frames=n_frames,
        key_phases=key_phases,
        key_rule=c.typed(meta, "key_rule", str, default=""),
        settings=dict(c.typed(meta, "settings", dict, default={})),
        training=list(training),
        code_version=dict(c.typed(meta, "code_version", dict, default={})),
        pose=pose,
        calibration=dict(calibration),
    )
    if not actions:
        raise InputError("priors file holds no actions", path)
    return priors


def _parse_pose(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], c: ModelCheck) -> LearntPrior:
    path = c.path
    entry = c.typed(meta, "pose_prior", dict)
    q = c.integer(entry, "n_components", low=0, high=N_ANGLES, where="pose_prior")
    mean = c.array(arrays, "pose_mean", (N_ANGLES,))
    W = c.array(arrays, "pose_W", (N_ANGLES, q))
    Q = c.array(arrays, "pose_change_cov", (N_ANGLES, N_ANGLES))
    G1 = c.array(arrays, "pose_global_change_cov", (6, 6))
    G2 = c.array(arrays, "pose_global_accel_cov", (6, 6))
    heldout = c.typed(entry, "heldout_loglik", dict, "pose_prior", default={})
    loglik: dict[int, float] = {}
    for k, v in heldout.items():
        if not (isinstance(k, str) and k.isdigit()):
            raise c.fail(f"pose_prior.heldout_loglik has key {k[:20]!r}, expected a number of components")
        loglik[int(k)] = c.number(v, f"pose_prior.heldout_loglik.{k}")
    pose = LearntPrior(mean, W, c.sigma2(entry, "pose prior"), Q, G1, G2, loglik)
    try:  # symmetric, positive (semi-)definite: the tracker's own checks (tracking.pose_prior)
        pose.pose_prior()
    except (ValueError, np.linalg.LinAlgError) as error:
        raise InputError(f"pose prior: {error}", path) from None
    c.floor(Q, "pose_change_cov")  # definite, and not by a hair: the filter inverts it
    return pose


def unconverged_actions(priors: Priors) -> list[str]:
    """Names of the actions whose EM stopped at ``max_iter`` before converging."""
    return [name for name, a in priors.actions.items() if a.em.get("converged") is False]


def _range(values: Mapping[str, float]) -> str:
    v = list(values.values())
    return f"{min(v):.2f}-{max(v):.2f} over {len(v)} held-out subjects (mean {np.mean(v):.2f})"


def _yes_no(value: object) -> str:
    return "?" if value is None else "yes" if value else "NO"


def summary_lines(priors: Priors, *, max_training: int | None = None) -> list[str]:
    """Human-readable summary (``replay train --info``); ``max_training`` caps the recordings listed."""
    lines = [
        f"priors: {len(priors.actions)} action(s), {priors.n_frames} aligned frames x {N_ANGLES} finger angles,"
        f" key phases {list(priors.key_phases)}",
        "code version: " + (", ".join(f"{k} {v}" for k, v in sorted(priors.code_version.items())) or "unknown"),
        "settings: " + ", ".join(f"{k}={v}" for k, v in sorted(priors.settings.items()) if k != "angles"),
        f"{'action':<20} {'q':>3} {'execs':>5} {'est.keys':>8} {'expl.var':>8} {'sigma (deg)':>11} {'EM iters':>8}"
        f" {'converged':>9}",
    ]
    for a in priors.actions.values():
        ratio = float(np.sum(a.explained_variance_ratio))
        lines.append(
            f"{a.name:<20} {a.model.n_components:>3} {a.n_executions:>5} {a.n_estimated_key_frames:>8}"
            f" {ratio:>8.3f} {np.degrees(np.sqrt(a.model.sigma2)):>11.2f} {a.em.get('n_iter', '?'):>8}"
            f" {_yes_no(a.em.get('converged')):>9}"
        )
    gaps = [a.em["loglik_closed_form"] - a.em["loglik"] for a in priors.actions.values()
            if "loglik" in a.em and "loglik_closed_form" in a.em]
    if gaps:
        lines.append(f"EM vs closed-form ML: largest mean log-likelihood shortfall {max(gaps):.3g} nats per execution")
    if priors.pose is not None:
        p = priors.pose
        lines.append(f"pose prior: pooled PPCA of every training frame's angles, q = {p.n_components}"
                     + (" (best held-out log-likelihood, leave one subject out)" if p.heldout_loglik else "")
                     + f", sigma {np.degrees(np.sqrt(p.sigma2)):.2f} deg; change s.d. "
                     f"{np.degrees(np.sqrt(np.mean(np.diag(p.change_cov)))):.2f} deg/frame (angles), "
                     f"{1000 * np.sqrt(np.mean(np.diag(p.global_change_cov)[:3])):.1f} mm, "
                     f"{np.degrees(np.sqrt(np.mean(np.diag(p.global_change_cov)[3:]))):.2f} deg/frame (global)")
    cal = priors.calibration
    if cal.get("pooled"):
        lines.append("calibration (leave one subject out, Mahalanobis per dimension, 1 = calibrated): pooled "
                     + _range(cal["pooled"]) + ("; per-action phase marginals " + _range(cal["actions"])
                                                if cal.get("actions") else ""))
    lines.append(f"training set: {len(priors.training)} recording(s)")

    def where(t: dict[str, Any]) -> str:
        dataset = t.get("dataset")
        return str(dataset.get("path")) if isinstance(dataset, dict) and dataset.get("path") else str(t.get("name", "?"))

    # Listed by path (the dataset's, else the file name), as a reader looks for them; stored in sha256 order.
    ordered = sorted(priors.training, key=where)
    shown = ordered if max_training is None else ordered[:max_training]
    versions = sorted({d["version"] for t in priors.training if isinstance(d := t.get("dataset"), dict)
                       and isinstance(d.get("version"), str)})
    if versions:
        lines.append("dataset version(s): " + ", ".join(versions))
    for t in shown:
        dataset = t.get("dataset")
        version = f", dataset {str(dataset.get('version'))[:12]}" if isinstance(dataset, dict) else ""
        lines.append(f"  {where(t)}  ({t.get('subject', '?')}, {t.get('executions', '?')} executions{version})  "
                     f"sha256 {t.get('sha256', '?')}")
    if len(shown) < len(priors.training):
        lines.append(f"  ... {len(priors.training) - len(shown)} more")
    return lines
