"""The classifier's direction features: the formula, magnitude invariance against the raw
(paper) features, save/load, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
from fdi._models._classifier import _soft_normalise

DIRS = np.array([[1.0, 0, 0], [0, -1.0, 0], [0.6, 0, 0.8]])  # classes 1..3


def _data(rng, mags, n=60):
    x = [0.05 * rng.standard_normal((n, 3))]
    y = [np.zeros(n, np.int32)]
    for c, d in enumerate(DIRS, start=1):
        for m in mags:
            x.append(m * d + 0.05 * rng.standard_normal((n, 3)))
            y.append(np.full(n, c, np.int32))
    return np.concatenate(x), np.concatenate(y)


def test_soft_normalise_formula():
    e = np.array([[3.0, 4.0, 0.0], [0.003, 0.0, 0.0]])
    s, k = np.array([1.0, 2.0, 1.0]), 3.0
    z = e / s
    expect = z / np.sqrt(1 + (z ** 2).sum(1, keepdims=True) / k ** 2)
    np.testing.assert_allclose(_soft_normalise(jnp.asarray(e), jnp.asarray(s), k), expect)
    # large residuals go to radius -> kappa, small ones stay
    big = np.asarray(_soft_normalise(jnp.asarray([[1e6, 0.0, 0.0]]), jnp.ones(3), k))
    np.testing.assert_allclose(big, [[k, 0, 0]], rtol=1e-9)


def test_direction_features_generalise_to_large_magnitudes():
    rng = np.random.default_rng(0)
    train = _data(rng, (0.5, 1.0))
    test = _data(rng, (8.0,))  # eight times the largest trained fault
    key = jax.random.key(0)
    raw = fdi.fit_classifier(*train, 12, key=key, n_init=1)
    dirn = fdi.fit_classifier(*train, 12, key=key, n_init=1, features="direction",
                              softness=2.0)
    faulty = test[1] > 0
    acc = lambda clf: np.mean(  # noqa: E731
        np.argmax(np.asarray(fdi.classify(clf, test[0][faulty])), 1) == test[1][faulty])
    assert acc(dirn) > 0.95
    assert acc(raw) < 0.7
    # the default scale is the no_fault std of the training residuals
    np.testing.assert_allclose(dirn.feature_scale, np.std(train[0][train[1] == 0], axis=0))


@pytest.mark.slow  # a classifier trained on closed-loop runs
def test_detector_with_direction_classifier_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    u = rng.uniform(size=(120, 2))
    y = rng.uniform(size=(120, 3))
    model = fdi.init_narx(jnp.asarray(u), jnp.asarray(y), 4, key=jax.random.key(0),
                          centres="random", n_init=1)
    clf = fdi.fit_classifier(*_data(rng, (1.0,), n=20), 6, key=jax.random.key(1), n_init=1,
                             features="direction", softness=2.5)
    det = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(3)), clf, 0.9)
    fdi.save_detector(tmp_path / "d", det)
    back, _ = fdi.load_detector(tmp_path / "d")
    assert back.classifier.features == "direction" and back.classifier.softness == 2.5
    e = rng.standard_normal((7, 3))
    np.testing.assert_array_equal(fdi.classify(back.classifier, e), fdi.classify(clf, e))


def test_feature_errors():
    rng = np.random.default_rng(2)
    x, y = _data(rng, (1.0,), n=10)
    with pytest.raises(ValueError, match="`features` must be one of"):
        fdi.fit_classifier(x, y, 4, key=jax.random.key(0), features="norm")
    with pytest.raises(ValueError, match="`feature_scale` must be positive"):
        fdi.fit_classifier(x, y, 4, key=jax.random.key(0), features="direction",
                           feature_scale=[1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="no_fault residuals"):
        fdi.fit_classifier(x[y > 0], y[y > 0], 4, key=jax.random.key(0), features="direction")
