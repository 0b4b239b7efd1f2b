"""tracking.shape_model: the log size is a coordinate of its own, PCA against a direct weighted covariance."""

from __future__ import annotations

import numpy as np
import pytest

from handreplay.recorder.synth.generator import make_subjects
from handreplay.tracking.hand_model import default_shape, forward_kinematics_local
from handreplay.tracking.shape_model import SHAPE_DIM, ShapeModel, shape_from_vector, shape_vector


@pytest.fixture(scope="module")
def shapes() -> list:
    return [s.shape for s in make_subjects(7, 24)]


@pytest.fixture(scope="module")
def model(shapes) -> ShapeModel:
    return ShapeModel(n_components=5).fit(shapes)


def test_shape_vector_round_trips_and_the_hand_length_comes_out_exact(shapes) -> None:
    for shape in shapes[:5]:
        v, L = shape_vector(shape)
        assert L == pytest.approx(shape.hand_length())
        back = shape_from_vector(v, L)
        for name, value in shape.to_arrays().items():
            assert np.allclose(getattr(back, name), value, atol=1e-12), name
        assert shape_from_vector(v, 0.2).hand_length() == pytest.approx(0.2, rel=1e-12)


def test_the_size_coordinate_only_scales_the_hand(model) -> None:
    c = model.prior_mean() + np.concatenate([[0.0], 0.5 * np.sqrt(model.variances_)])
    a = model.shape(c)
    k = 1.17
    b = model.shape(c + np.concatenate([[np.log(k)], np.zeros(model.n_coordinates - 1)]))
    assert b.hand_length() == pytest.approx(k * a.hand_length(), rel=1e-12)
    assert np.allclose(forward_kinematics_local(np.zeros(20), b), k * forward_kinematics_local(np.zeros(20), a),
                       atol=1e-12)


def test_pca_matches_the_eigenvectors_of_the_weighted_covariance(shapes) -> None:
    # Subject "a" has 20 shapes, the other 4 one each: every subject weighs the same, so "a"'s
    # shapes share one subject's weight (numpy's weighted covariance, independently).
    names = ["a"] * 20 + ["b", "c", "d", "e"]
    model = ShapeModel(n_components=3).fit(shapes, names)
    V = np.array([shape_vector(s)[0] for s in shapes])
    w = np.array([1 / 20] * 20 + [1.0] * 4)
    assert np.allclose(model.mean_, np.average(V, axis=0, weights=w))
    C = np.cov(V.T, aweights=w, bias=True)
    evals, evecs = np.linalg.eigh(C)
    order = np.argsort(evals)[::-1][:3]
    assert np.allclose(model.variances_, evals[order], rtol=1e-8)
    for i, j in enumerate(order):  # the same axes up to sign
        assert abs(model.components_[i] @ evecs[:, j]) == pytest.approx(1.0, abs=1e-8)
    assert np.allclose(model.components_ @ model.components_.T, np.eye(3), atol=1e-12)
    logL = np.log([s.hand_length() for s in shapes])
    assert model.log_size_mean_ == pytest.approx(np.average(logL, weights=w))


def test_coordinates_of_a_model_shape_are_recovered_and_the_prior_mean_is_the_mean_shape(model) -> None:
    c = model.prior_mean() + np.concatenate([[0.05], np.sqrt(model.variances_) * [1.0, -0.5, 0.3, 0.0, 0.8]])
    # Exact up to the renormalisation to the given hand length (the vector's own length is ~1, not 1).
    assert np.allclose(model.coordinates(model.shape(c)), c, atol=1e-4)
    assert model.mean_shape().hand_length() == pytest.approx(np.exp(model.log_size_mean_))
    assert model.prior_precision()[0] == pytest.approx(model.log_size_std_**-2)
    assert model.reconstruction_error(model.shape(c)) < 1e-5


def test_a_shape_outside_the_training_span_has_a_reconstruction_error(model) -> None:
    far = default_shape().to_arrays()
    far["bone_lengths"] = far["bone_lengths"] * np.array([[1.4, 1.0, 1.0]] + [[1.0, 1.0, 1.0]] * 4)  # a long thumb
    from handreplay.tracking.hand_model import HandShape

    assert model.reconstruction_error(HandShape.from_arrays(far)) > 1e-3


def test_arrays_round_trip_and_bad_arrays_are_refused(model) -> None:
    back = ShapeModel.from_arrays(model.to_arrays())
    c = model.prior_mean() + 0.01
    for name, value in model.shape(c).to_arrays().items():
        assert np.array_equal(getattr(back.shape(c), name), value)
    bad = model.to_arrays()
    bad["components"] = bad["components"][:, :10]
    with pytest.raises(ValueError, match="inconsistent"):
        ShapeModel.from_arrays(bad)
    bad = model.to_arrays()
    del bad["variances"]
    with pytest.raises(ValueError, match="lacks variances"):
        ShapeModel.from_arrays(bad)
    bad = model.to_arrays()
    bad["mean"] = np.full(SHAPE_DIM, np.nan)
    with pytest.raises(ValueError, match="finite"):
        ShapeModel.from_arrays(bad)


def test_fit_refuses_too_few_shapes_and_too_many_components(shapes) -> None:
    with pytest.raises(ValueError, match="at least 2"):
        ShapeModel().fit(shapes[:1])
    with pytest.raises(ValueError, match="n_components"):
        ShapeModel(n_components=24).fit(shapes)
    with pytest.raises(ValueError, match="subject names"):
        ShapeModel(2).fit(shapes, ["a"])


def test_local_jacobian_agrees_with_central_differences(model) -> None:
    rng = np.random.default_rng(2)
    c = model.prior_mean() + np.concatenate([[0.1], np.sqrt(model.variances_) * rng.normal(size=5)])
    angles = rng.uniform(-0.3, 0.9, size=(4, 20))
    p, J = model.local_jacobian(c, angles)
    assert np.allclose(p, forward_kinematics_local(angles, model.shape(c)))
    h = 1e-6
    for i in range(5):
        e = np.zeros_like(c)
        e[i + 1] = h
        fd = (forward_kinematics_local(angles, model.shape(c + e)) - forward_kinematics_local(angles, model.shape(c - e)))
        assert np.allclose(J[..., i], fd / (2 * h), atol=1e-8), i


def test_the_residual_is_each_held_out_subjects_distance_from_the_others_span(shapes) -> None:
    # sigma^2 by hand: for each subject, PCA (numpy's eigh of the weighted covariance) of the others,
    # the held-out vectors' squared distance from that span per discarded dimension; mean over subjects.
    names = [f"s{i % 6}" for i in range(len(shapes))]
    k = 4
    model = ShapeModel(n_components=k, residual=True).fit(shapes, names)
    V = np.array([shape_vector(s)[0] for s in shapes])
    labels = np.array(names)
    expected = []
    for name in sorted(set(names)):
        rest = labels != name
        counts = {n: int(np.sum(labels[rest] == n)) for n in set(labels[rest])}
        w = np.array([1.0 / counts[n] for n in labels[rest]])
        mean = np.average(V[rest], axis=0, weights=w)
        evals, evecs = np.linalg.eigh(np.cov(V[rest].T, aweights=w, bias=True))
        U = evecs[:, np.argsort(evals)[::-1][:k]]
        d = V[~rest] - mean
        r = d - d @ U @ U.T
        expected.append(np.mean(np.sum(r * r, axis=1)) / (SHAPE_DIM - k))
    assert model.noise_variance_ == pytest.approx(np.mean(expected), rel=1e-8)
    # The completed basis: orthonormal, its first k rows the learnt model's, the rest at sigma^2.
    plain = ShapeModel(n_components=k).fit(shapes, names)
    assert model.components_.shape == (SHAPE_DIM, SHAPE_DIM)
    assert np.allclose(model.components_ @ model.components_.T, np.eye(SHAPE_DIM), atol=1e-12)
    assert np.array_equal(model.components_[:k], plain.components_)
    assert np.array_equal(model.variances_[:k], plain.variances_)
    assert np.all(model.variances_[k:] == model.noise_variance_)
    # Every shape is now reachable: the coordinates of a shape reconstruct it exactly.
    outsider = shapes[3]
    assert model.reconstruction_error(outsider) < 1e-12 < plain.reconstruction_error(outsider)


def test_a_residual_model_round_trips_and_its_learnt_part_is_the_plain_model(shapes) -> None:
    names = [f"s{i % 6}" for i in range(len(shapes))]
    model = ShapeModel(n_components=4, residual=True).fit(shapes, names)
    back = ShapeModel.from_arrays(model.to_arrays())
    assert back.n_learnt_ == 4 and back.noise_variance_ == model.noise_variance_
    assert np.array_equal(back.components_, model.components_)
    plain = ShapeModel(n_components=4).fit(shapes, names)
    learnt = model.learnt()
    for key, value in plain.to_arrays().items():
        assert np.array_equal(learnt.to_arrays()[key], value), key
    assert plain.learnt() is plain
    arrays = model.to_arrays()
    arrays["variances"] = arrays["variances"].copy()
    arrays["variances"][-1] *= 2.0  # a residual direction off sigma^2: not this model
    with pytest.raises(ValueError, match="residual"):
        ShapeModel.from_arrays(arrays)
    with pytest.raises(ValueError, match="3 subjects"):
        ShapeModel(n_components=2, residual=True).fit(shapes[:6], ["a", "b"] * 3)
