"""A low-dimensional model of hand shapes: the log hand size plus PCA of the size-normalised shape.

A ``HandShape`` (``tracking.hand_model``) holds the wrist and the five finger bases in the palm
frame, the fingers' rest rotations and their 15 bone lengths (joint tilts are not modelled: every
calibrated and synthetic training shape has none). Its *size* is its ``hand_length()`` L (wrist to
middle fingertip in the flat hand, the length a person measures with a ruler). The shape vector of
a shape is

    v(shape) = [wrist / L, bases / L, bone_lengths / L, lever * rest_rotvecs]       (48,)

(positions and lengths in hand lengths, rest rotations in radians times ``lever``, so that a
rotation counts about as much as the displacement it gives a finger of ``lever`` hand lengths).
The model is a PCA of v over the training shapes, with the log size as a separate coordinate:

    coordinates c = [log L, a_1 .. a_k],   v = mean + sum_i a_i component_i,
    shape(c) = unvec(v) scaled so that its hand length is exactly exp(c_0),

and a Gaussian prior: log L ~ N(log_size_mean, log_size_std^2), a_i ~ N(0, variance_i)
independently. Training weighs every *subject* equally (a subject with 25 calibrated sequences
counts as much as one with a single shape), so the prior describes the spread of hands between
people, not between recordings.

The residual (``residual=True``): a new person's hand is not in the span of k components learnt
from a dozen people. The model is then probabilistic PCA's density (Tipping and Bishop 1999,
"Probabilistic principal component analysis", eq. 3 and 7), v ~ N(mean, W W^T + sigma^2 I), in its
eigenbasis: the k learnt components with their variances, completed by an orthonormal basis of
the other 48 - k directions, each with variance sigma^2. Where PPCA's maximum-likelihood sigma^2 is
the training shapes' own mean discarded variance, which underrates a new hand's, sigma^2 here is
the held-out one: leave one subject out, fit the k components to the others, and average the
held-out subject's squared distance from their span per discarded dimension, every subject
weighing the same. Many views then move the shape off the learnt span where the keypoints ask for
it; one view, whose keypoints say little about a proportion, leaves it near the span.

Why size is a coordinate of its own: a single pinhole camera sees a hand of size s L at depth s z
exactly as one of size L at depth z (``HandShape.scaled`` scales about the palm centre, the pose's
translation, and projection divides by depth). Keypoints alone therefore never determine
``c_0``; only its prior does (``tracking.shape_fit``). The proportions ``a`` change the image and
are observable from several frames of different poses.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from handreplay.tracking.hand_model import FINGER_KEYPOINTS, HandShape, forward_kinematics_local
from handreplay.tracking.rotations import left_jacobian, rotvec_to_matrix, skew

DEFAULT_LEVER = 0.5
"""Hand lengths per radian of rest rotation in the shape vector (a finger is about half the hand)."""
SHAPE_DIM = 48
_SLICES = {"wrist": slice(0, 3), "bases": slice(3, 18), "bone_lengths": slice(18, 33), "rest_rotvecs": slice(33, 48)}


def shape_vector(shape: HandShape, lever: float = DEFAULT_LEVER) -> tuple[np.ndarray, float]:
    """(v (48,), hand length L) of ``shape`` (module docstring)."""
    L = shape.hand_length()
    v = np.empty(SHAPE_DIM)
    v[_SLICES["wrist"]] = shape.wrist / L
    v[_SLICES["bases"]] = shape.bases.ravel() / L
    v[_SLICES["bone_lengths"]] = shape.bone_lengths.ravel() / L
    v[_SLICES["rest_rotvecs"]] = lever * shape.rest_rotvecs.ravel()
    return v, L


def shape_from_vector(v: np.ndarray, size: float, lever: float = DEFAULT_LEVER) -> HandShape:
    """The shape of vector ``v`` (48,) with hand length exactly ``size`` (metres).

    Without joint tilts the flat hand's middle fingertip is its base plus the summed bone lengths
    along the rest frame's -y axis, so the hand length of ``v`` is computed directly (no kinematics).
    """
    v = np.asarray(v, dtype=float)
    if v.shape != (SHAPE_DIM,):
        raise ValueError(f"shape vector must have shape ({SHAPE_DIM},), got {v.shape}")
    wrist = v[_SLICES["wrist"]]
    bases = v[_SLICES["bases"]].reshape(5, 3)
    lengths = np.maximum(v[_SLICES["bone_lengths"]].reshape(5, 3), 1e-4)
    rest = v[_SLICES["rest_rotvecs"]].reshape(5, 3) / lever
    tip = bases[2] - lengths[2].sum() * rotvec_to_matrix(rest[2])[:, 1]
    k = float(size) / float(np.linalg.norm(tip - wrist))
    return HandShape(wrist=wrist * k, bases=bases * k, rest_rotvecs=rest, bone_lengths=lengths * k)


class ShapeModel:
    """PCA shape model with a log-size coordinate and a Gaussian prior (module docstring).

    Constructor arguments are stored as given; ``fit`` sets the learnt attributes (ending in ``_``):
    ``mean_`` (48,), ``components_`` (k, 48) orthonormal rows, ``variances_`` (k,) the subject-weighted
    variance along each, ``log_size_mean_``, ``log_size_std_``, ``explained_variance_ratio_`` (k,),
    ``n_subjects_``, ``n_shapes_``; with ``residual``, ``noise_variance_`` (the held-out sigma^2 of the
    module docstring) and ``components_`` completed to all 48 directions (``n_learnt_`` of them learnt).
    """

    def __init__(self, n_components: int = 6, lever: float = DEFAULT_LEVER, min_log_size_std: float = 0.05,
                 residual: bool = False) -> None:
        self.n_components = n_components
        self.lever = lever
        self.min_log_size_std = min_log_size_std
        self.residual = residual

    @property
    def n_coordinates(self) -> int:
        """1 (log size) + the number of components."""
        return 1 + int(self.components_.shape[0])

    def fit(self, shapes: Sequence[HandShape], subjects: Sequence[str] | None = None,
            size_from: Sequence[bool] | None = None) -> ShapeModel:
        """Learn the model from ``shapes`` of ``subjects`` (one name per shape; default: each its own subject).

        Every subject weighs 1 in the mean, the covariance and the size prior, shared equally by its shapes.
        ``size_from`` (one bool per shape; default all) selects the shapes whose hand lengths make the size
        prior: a generator's subjects have the sizes it was told to draw, not people's. The size prior's
        std is at least ``min_log_size_std`` (a few training subjects of one data set can have nearly equal
        sizes; people's hands do not).
        """
        if len(shapes) < 2:
            raise ValueError(f"a shape model needs at least 2 shapes, got {len(shapes)}")
        subjects = [str(i) for i in range(len(shapes))] if subjects is None else [str(s) for s in subjects]
        if len(subjects) != len(shapes):
            raise ValueError(f"{len(subjects)} subject names for {len(shapes)} shapes")
        if not 1 <= int(self.n_components) <= min(len(shapes) - 1, SHAPE_DIM):
            raise ValueError(f"n_components must be in 1..{min(len(shapes) - 1, SHAPE_DIM)}, got {self.n_components}")
        if not self.lever > 0:
            raise ValueError(f"lever must be positive, got {self.lever}")
        V, L = zip(*(shape_vector(s, self.lever) for s in shapes))
        V, logL = np.array(V), np.log(np.array(L))
        self.mean_, s, Vt = _weighted_pca(V, np.asarray(subjects))
        k = int(self.n_components)
        self.components_ = Vt[:k].copy()
        self.variances_ = s[:k] ** 2
        self.explained_variance_ratio_ = self.variances_ / float(np.sum(s**2))
        sized = np.ones(len(shapes), dtype=bool) if size_from is None else np.asarray(size_from, dtype=bool)
        if sized.shape != (len(shapes),) or not sized.any():
            raise ValueError("size_from must select at least one of the shapes")
        _, inv_s, counts_s = np.unique(np.asarray(subjects)[sized], return_inverse=True, return_counts=True)
        ws = 1.0 / counts_s[inv_s]
        ws /= ws.sum()
        self.log_size_mean_ = float(ws @ logL[sized])
        self.log_size_std_ = max(float(np.sqrt(ws @ (logL[sized] - self.log_size_mean_) ** 2)),
                                 float(self.min_log_size_std))
        self.n_subjects_ = int(len(set(subjects)))
        self.n_shapes_ = int(len(shapes))
        self.n_learnt_ = k
        self.noise_variance_ = 0.0
        if self.residual:
            self._complete(_held_out_residual(V, subjects, k))
        return self

    def _complete(self, noise_variance: float) -> None:
        """Complete the k learnt components with the other 48 - k directions at ``noise_variance`` each."""
        k = self.n_learnt_
        if not noise_variance > 0:
            raise ValueError(f"the held-out residual variance must be positive, got {noise_variance!r}")
        # The rows of V^T beyond the rank of the learnt components span their orthogonal complement.
        _, _, vt = np.linalg.svd(self.components_[:k], full_matrices=True)
        self.components_ = np.vstack([self.components_[:k], vt[k:]])
        self.variances_ = np.concatenate([self.variances_[:k], np.full(SHAPE_DIM - k, float(noise_variance))])
        self.explained_variance_ratio_ = np.concatenate([self.explained_variance_ratio_[:k], np.zeros(SHAPE_DIM - k)])
        self.noise_variance_ = float(noise_variance)

    # -- coordinates and shapes

    def shape(self, coordinates: np.ndarray) -> HandShape:
        """The shape at ``coordinates`` [log size, a_1..a_k]."""
        c = self._check(coordinates)
        return shape_from_vector(self.mean_ + c[1:] @ self.components_, float(np.exp(c[0])), self.lever)

    def local_jacobian(self, coordinates: np.ndarray, angles: np.ndarray,
                       shape: HandShape | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Palm-frame joints (N, 21, 3) of finger angles (N, 20) under ``shape(coordinates)``, and their
        derivatives (N, 21, 3, k) with respect to the proportions a (the size held fixed). ``shape``:
        ``shape(coordinates)`` when the caller has it already.

        Analytic (no joint tilts): with the unit shape U of ``v = mean + a W`` (hand length h) and the
        scale s = size / h, the joints are p = s P(v), P the flat-hand-free kinematics of U, so
        dp/dv = s dP/dv - (s / h) P dh/dv. In dP/dv the wrist and a finger's base move their joints
        one for one, a bone length moves the joints beyond it along the bone, and a finger's rest
        rotation r turns its chain about its base: dP = [b - P]x J_l(r) dr (J_l the left Jacobian
        of SO(3); r = v / lever). dh/dv follows from h = |b_middle - (sum of its lengths) A e_y - wrist|.
        """
        c = self._check(coordinates)
        angles = np.atleast_2d(np.asarray(angles, dtype=float))
        v = self.mean_ + c[1:] @ self.components_
        wrist, bases = v[_SLICES["wrist"]], v[_SLICES["bases"]].reshape(5, 3)
        lengths = np.maximum(v[_SLICES["bone_lengths"]].reshape(5, 3), 1e-4)
        rest = v[_SLICES["rest_rotvecs"]].reshape(5, 3) / self.lever
        A = rotvec_to_matrix(rest)
        Jl = left_jacobian(rest)  # (5, 3, 3)
        m = bases[2] - lengths[2].sum() * A[2][:, 1] - wrist
        h = float(np.linalg.norm(m))
        scale = float(np.exp(c[0])) / h
        shape = self.shape(c) if shape is None else shape
        p = forward_kinematics_local(angles, shape)  # (N, 21, 3) = scale * P
        P = p / scale
        n = P.shape[0]
        J = np.zeros((n, 21, 3, SHAPE_DIM))
        J[:, 0, :, 0:3] = np.eye(3)
        for f in range(5):
            chain = FINGER_KEYPOINTS[f]
            for i in range(3):  # the base moves its finger's joints one for one
                J[..., 3 + 3 * f + i][:, chain, i] = 1.0
            prev = P[:, chain[0]]
            for j in range(3):
                direction = (P[:, chain[j + 1]] - prev) / lengths[f, j]  # (N, 3)
                J[..., 18 + 3 * f + j][:, chain[j + 1:]] = direction[:, None, :]
                prev = P[:, chain[j + 1]]
            lever_arm = bases[f] - P[:, chain[1:]]  # (N, 3, 3): the joints beyond the base
            turn = skew(lever_arm) @ Jl[f] / self.lever  # (N, 3, 3, 3)
            for i in range(3):
                J[..., 33 + 3 * f + i][:, chain[1:]] = turn[..., i]
        # The hand length's gradient with respect to v.
        dh = np.zeros(SHAPE_DIM)
        u = m / h
        dh[_SLICES["wrist"]] = -u
        dh[3 + 6:3 + 9] = u
        dh[18 + 6:18 + 9] = -(u @ A[2][:, 1])
        dh[33 + 6:33 + 9] = lengths[2].sum() * (u @ skew(A[2][:, 1]) @ Jl[2]) / self.lever
        Jv = scale * J - (scale / h) * P[..., None] * dh
        return p, Jv @ self.components_.T

    def coordinates(self, shape: HandShape) -> np.ndarray:
        """Least-squares coordinates of ``shape``: its log size and the projection of its vector."""
        v, L = shape_vector(shape, self.lever)
        return np.concatenate([[np.log(L)], self.components_ @ (v - self.mean_)])

    def reconstruction_error(self, shape: HandShape) -> float:
        """RMS distance (m) between the flat-hand joints of ``shape`` and of its model reconstruction."""
        from handreplay.tracking.hand_model import forward_kinematics_local

        a = forward_kinematics_local(np.zeros(20), shape)
        b = forward_kinematics_local(np.zeros(20), self.shape(self.coordinates(shape)))
        return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=-1))))

    def learnt(self) -> ShapeModel:
        """This model without the residual: its learnt components alone (``self`` when it has none)."""
        if not self.noise_variance_ > 0:
            return self
        k = self.n_learnt_
        arrays = self.to_arrays()
        del arrays["residual"]
        for key in ("components", "variances", "explained_variance_ratio"):
            arrays[key] = arrays[key][:k]
        model = ShapeModel.from_arrays(arrays)
        model.min_log_size_std = self.min_log_size_std
        return model

    def prior_mean(self) -> np.ndarray:
        """(1 + k,) prior mean of the coordinates: the mean log size, zero proportions."""
        return np.concatenate([[self.log_size_mean_], np.zeros(self.components_.shape[0])])

    def prior_precision(self) -> np.ndarray:
        """(1 + k,) diagonal of the prior's precision (inverse variances)."""
        return 1.0 / np.concatenate([[self.log_size_std_**2], self.variances_])

    def mean_shape(self) -> HandShape:
        """The shape at the prior mean: what a tracker uses before it has seen any frame."""
        return self.shape(self.prior_mean())

    def _check(self, coordinates: np.ndarray) -> np.ndarray:
        c = np.asarray(coordinates, dtype=float)
        if c.shape != (self.n_coordinates,) or not np.all(np.isfinite(c)):
            raise ValueError(f"coordinates must be {self.n_coordinates} finite values, got {c.shape}")
        return c

    # -- persistence (the arrays a file stores; formats.shape_file reads and writes them)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every learnt array and setting as float64 arrays, keyed by name."""
        return {
            "mean": self.mean_.copy(),
            "components": self.components_.copy(),
            "variances": self.variances_.copy(),
            "explained_variance_ratio": self.explained_variance_ratio_.copy(),
            "log_size": np.array([self.log_size_mean_, self.log_size_std_]),
            "lever": np.array(float(self.lever)),
            "counts": np.array([self.n_subjects_, self.n_shapes_], dtype=np.float64),
        } | ({"residual": np.array([self.n_learnt_, self.noise_variance_])} if self.noise_variance_ > 0 else {})

    @classmethod
    def from_arrays(cls, d: Mapping[str, np.ndarray]) -> ShapeModel:
        """Inverse of ``to_arrays``; ``ValueError`` on missing keys, wrong shapes or non-finite values."""
        required = ("mean", "components", "variances", "explained_variance_ratio", "log_size", "lever", "counts")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"shape model lacks {', '.join(missing)}")
        a = {k: np.asarray(d[k], dtype=np.float64) for k in required}
        if not all(np.all(np.isfinite(v)) for v in a.values()):
            raise ValueError("shape model arrays must be finite")
        k = a["components"].shape[0] if a["components"].ndim == 2 else -1
        if (a["mean"].shape != (SHAPE_DIM,) or a["components"].shape != (k, SHAPE_DIM) or k < 1
                or a["variances"].shape != (k,) or a["explained_variance_ratio"].shape != (k,)
                or a["log_size"].shape != (2,) or a["lever"].shape != () or a["counts"].shape != (2,)):
            raise ValueError("shape model arrays have inconsistent shapes")
        if np.any(a["variances"] <= 0) or a["log_size"][1] <= 0 or a["lever"] <= 0:
            raise ValueError("shape model variances, size std and lever must be positive")
        model = cls(n_components=k, lever=float(a["lever"]))
        model.mean_ = a["mean"]
        model.components_ = a["components"]
        model.variances_ = a["variances"]
        model.explained_variance_ratio_ = a["explained_variance_ratio"]
        model.log_size_mean_, model.log_size_std_ = float(a["log_size"][0]), float(a["log_size"][1])
        model.n_subjects_, model.n_shapes_ = int(a["counts"][0]), int(a["counts"][1])
        model.n_learnt_, model.noise_variance_ = k, 0.0
        if "residual" in d:  # a completed model: its learnt components, then the residual's directions
            r = np.asarray(d["residual"], dtype=np.float64)
            if (r.shape != (2,) or not np.all(np.isfinite(r)) or not r[1] > 0 or k != SHAPE_DIM
                    or not 1 <= r[0] < SHAPE_DIM or r[0] != int(r[0])
                    or not np.allclose(a["variances"][int(r[0]):], r[1])):
                raise ValueError("shape model residual is inconsistent with its components")
            model.residual, model.n_learnt_, model.noise_variance_ = True, int(r[0]), float(r[1])
        return model


def _held_out_residual(V: np.ndarray, subjects: Sequence[str], k: int) -> float:
    """sigma^2 of the residual (module docstring): each subject's mean squared distance, per discarded
    dimension, from the span of k components fitted to the other subjects; the mean over subjects."""
    names = sorted(set(subjects))
    if len(names) < 3:
        raise ValueError(f"the held-out residual needs at least 3 subjects, got {len(names)}")
    labels = np.asarray(subjects)
    per_subject = []
    for name in names:
        rest = labels != name
        if rest.sum() <= k:
            raise ValueError(f"leaving out {name} leaves {int(rest.sum())} shapes, too few for {k} components")
        mean, _, Vt = _weighted_pca(V[rest], labels[rest])
        components = Vt[:k]
        d = V[~rest] - mean
        r = d - (d @ components.T) @ components
        per_subject.append(float(np.mean(np.sum(r * r, axis=1))) / (SHAPE_DIM - k))
    return float(np.mean(per_subject))


def _weighted_pca(V: np.ndarray, subjects: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, singular values and right singular vectors (rows) of shape vectors V, every subject
    weighing the same: the square roots of the subject-weighted variances along those directions."""
    _, inverse, counts = np.unique(subjects, return_inverse=True, return_counts=True)
    w = 1.0 / counts[inverse]
    w /= w.sum()
    mean = w @ V
    _, s, Vt = np.linalg.svd((V - mean) * np.sqrt(w)[:, None], full_matrices=False)
    return mean, s, Vt


__all__ = ["DEFAULT_LEVER", "SHAPE_DIM", "ShapeModel", "shape_from_vector", "shape_vector"]
