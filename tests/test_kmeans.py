"""K-means against scikit-learn and an exact separable case; the p-nearest width rule."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from sklearn.cluster import KMeans
from sklearn.datasets import make_blobs

from fdi import kmeans, p_nearest_widths


def test_exact_on_separable_set():
    rng = np.random.default_rng(0)
    means = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    groups = [m + 0.1 * rng.normal(size=(25, 2)) for m in means]
    x = np.concatenate(groups)
    res = kmeans(x, 4, key=jax.random.key(0))
    labels = np.asarray(res.labels)
    # each true group is exactly one cluster, and the clusters are distinct
    for g in range(4):
        assert len(set(labels[25 * g : 25 * (g + 1)])) == 1
    assert len(set(labels)) == 4
    centres = np.asarray(res.centres)
    inertia = 0.0
    for g, pts in enumerate(groups):
        np.testing.assert_allclose(centres[labels[25 * g]], pts.mean(0), rtol=0, atol=1e-12)
        inertia += ((pts - pts.mean(0)) ** 2).sum()
    np.testing.assert_allclose(res.inertia, inertia, rtol=1e-12)


@pytest.mark.parametrize(
    "name,k",
    [("blobs", 8), ("blobs", 15), ("uniform", 15), ("random_walk", 15)],
)
def test_inertia_matches_sklearn(name, k):
    rng = np.random.default_rng(1)
    # (2068, 6) with k = 15 is the shape of the NARX tests' regressors: one compile
    if name == "blobs":
        x = make_blobs(2068, 6, centers=8, random_state=0)[0]
    elif name == "uniform":  # no cluster structure: many local minima
        x = rng.uniform(size=(2068, 6))
    else:  # NARX-like: smooth trajectories
        x = np.cumsum(rng.normal(size=(2068, 6)), axis=0)
    res = kmeans(x, k, key=jax.random.key(0), n_init=10)
    sk = KMeans(k, n_init=10, random_state=0).fit(x)
    ratio = float(res.inertia) / sk.inertia_
    print(f"{name}: inertia ratio jax/sklearn = {ratio:.5f}")
    assert ratio < 1.01
    # the returned inertia is that of the returned centres and labels
    c, lab = np.asarray(res.centres), np.asarray(res.labels)
    np.testing.assert_allclose(res.inertia, ((x - c[lab]) ** 2).sum(), rtol=1e-10)
    d2 = ((x[:, None] - c[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(lab, d2.argmin(1))


def test_seeded_and_jittable():
    x = np.random.default_rng(2).uniform(size=(100, 2))  # the separable test's shape
    a = kmeans(x, 4, key=jax.random.key(3))
    b = kmeans(x, 4, key=jax.random.key(3))
    np.testing.assert_array_equal(a.centres, b.centres)
    f = jax.jit(lambda x, key: kmeans(x, 4, key=key))
    c = f(jnp.asarray(x), jax.random.key(3))
    np.testing.assert_allclose(c.centres, a.centres, rtol=1e-12)


def test_fewer_distinct_points_than_clusters():
    # Two distinct points, four clusters: must not produce NaN; inertia 0.
    x = np.repeat(np.array([[0.0, 0.0], [1.0, 1.0]]), 50, axis=0)
    res = kmeans(x, 4, key=jax.random.key(0))
    assert np.all(np.isfinite(res.centres))
    assert float(res.inertia) == 0.0


def test_bad_inputs():
    x = np.zeros((5, 2))
    with pytest.raises(ValueError, match="fewer than `k`"):
        kmeans(x, 6, key=jax.random.key(0))
    with pytest.raises(ValueError, match="`k`"):
        kmeans(x, 0, key=jax.random.key(0))
    bad = x.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="`x` must be finite"):
        kmeans(bad, 2, key=jax.random.key(0))
    bad[2, 1] = np.inf
    with pytest.raises(ValueError, match="`x` must be finite"):
        kmeans(bad, 2, key=jax.random.key(0))
    with pytest.raises(ValueError, match="n_init"):
        kmeans(x, 2, key=jax.random.key(0), n_init=0)
    with pytest.raises(ValueError, match="2-D"):
        kmeans(np.zeros(5), 2, key=jax.random.key(0))


def test_p_nearest_widths_brute_force():
    c = np.random.default_rng(4).normal(size=(9, 3))
    for p in (1, 5, 8):
        ref = []
        for i in range(9):
            d2 = sorted(((c[i] - c[j]) ** 2).sum() for j in range(9) if j != i)
            ref.append(np.sqrt(np.mean(d2[:p])))
        np.testing.assert_allclose(p_nearest_widths(c, p), ref, rtol=1e-13)
        np.testing.assert_allclose(p_nearest_widths(c, p, shared=True), np.mean(ref), rtol=1e-13)
    # jit and grad (where the neighbour sets do not change)
    g = jax.grad(lambda c: p_nearest_widths(c, 2, shared=True))(jnp.asarray(c))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(
        jax.jit(lambda c: p_nearest_widths(c, 2))(c), p_nearest_widths(c, 2), rtol=1e-14
    )


def test_p_nearest_bad_inputs():
    c = np.zeros((4, 2))
    for p in (0, 4, 1.5):
        with pytest.raises(ValueError, match="`p`"):
            p_nearest_widths(c, p)
    with pytest.raises(ValueError, match="at least 2"):
        p_nearest_widths(np.zeros((1, 2)), 1)
