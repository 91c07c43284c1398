"""RBF network: against a hand computation and NumPy; jit/vmap/grad; width validation."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdi import RBFNetwork, rbf_from_centres


def _numpy_rbf(x, c, s, w, b):
    d2 = ((x[None, :] - c) ** 2).sum(-1)
    phi = np.exp(-d2 / np.broadcast_to(s, d2.shape) ** 2)
    return w @ phi + b, phi


def _random_net(rng, h=7, d=3, m=2, per_unit=False):
    c = rng.normal(size=(h, d))
    s = rng.uniform(0.5, 2.0, size=(h,)) if per_unit else np.float64(1.3)
    return RBFNetwork(c, s, rng.normal(size=(m, h)), rng.normal(size=(m,))), (c, s)


def test_hand_computation():
    # centres 0 and 1 on a line, σ = 1, x = 0.5: both units give exp(−0.25).
    net = RBFNetwork([[0.0], [1.0]], 1.0, [[1.0, 2.0]], [0.5])
    y = net(jnp.array([0.5]))
    assert y.shape == (1,)
    np.testing.assert_allclose(y, [3 * np.exp(-0.25) + 0.5], rtol=0, atol=1e-15)
    np.testing.assert_allclose(net.features(jnp.array([0.0])), [1.0, np.exp(-1.0)], atol=1e-15)
    np.testing.assert_allclose(
        net.features(jnp.array([0.0]), with_bias=True), [1.0, np.exp(-1.0), 1.0], atol=1e-15
    )


@pytest.mark.parametrize("per_unit", [False, True])
def test_matches_numpy(per_unit):
    rng = np.random.default_rng(0)
    net, _ = _random_net(rng, per_unit=per_unit)
    for _ in range(5):
        x = rng.normal(size=3)
        y_ref, phi_ref = _numpy_rbf(
            x,
            np.asarray(net.centres),
            np.asarray(net.widths),
            np.asarray(net.weights),
            np.asarray(net.bias),
        )
        np.testing.assert_allclose(net(x), y_ref, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(net.features(x), phi_ref, rtol=1e-13, atol=1e-15)


def test_jit_vmap_grad():
    rng = np.random.default_rng(1)
    net, (c, s) = _random_net(rng, per_unit=True)
    xs = jnp.asarray(rng.normal(size=(11, 3)))
    plain = jnp.stack([net(x) for x in xs])
    np.testing.assert_allclose(eqx.filter_jit(lambda n, x: n(x))(net, xs[0]), plain[0], rtol=1e-14)
    np.testing.assert_allclose(jax.vmap(net)(xs), plain, rtol=1e-14)
    jit_vmap = eqx.filter_jit(lambda n, xs: jax.vmap(n)(xs))
    np.testing.assert_allclose(jit_vmap(net, xs), plain, rtol=1e-14)

    # grad wrt the input against the analytic Jacobian: dy/dx = Σ_i W_i φ_i (−2 (x − c_i)/σ_i²)
    x = xs[0]
    jac = jax.jacobian(net)(x)
    phi = np.asarray(net.features(x))
    dphi = (-2 * (np.asarray(x)[None] - c) / s[:, None] ** 2) * phi[:, None]
    np.testing.assert_allclose(jac, np.asarray(net.weights) @ dphi, rtol=1e-12, atol=1e-14)

    # grad wrt the parameters (all four fields) exists and is finite
    g = eqx.filter_grad(lambda n: jnp.sum(n(x) ** 2))(net)
    for leaf in jax.tree_util.tree_leaves(g):
        assert np.all(np.isfinite(leaf))
    # wrt the width: analytic d/dσ of φ_i = φ_i · 2 d²/σ³
    d2 = ((np.asarray(x)[None] - c) ** 2).sum(-1)
    dsig = np.asarray(net.weights) * (phi * 2 * d2 / s**3)[None]
    np.testing.assert_allclose(
        jax.jacobian(lambda w: eqx.tree_at(lambda n: n.widths, net, w)(x))(net.widths),
        dsig,
        rtol=1e-12,
        atol=1e-14,
    )


def test_no_recompile_on_new_values():
    rng = np.random.default_rng(2)
    f = eqx.filter_jit(eqx.debug.assert_max_traces(lambda n, x: n(x), max_traces=1))
    for seed in range(3):
        net, _ = _random_net(np.random.default_rng(seed))
        f(net, jnp.asarray(rng.normal(size=3)))


@pytest.mark.parametrize("widths", [0.0, -1.0, np.inf, [1.0, 0.0, 1.0], [1.0, -2.0, 3.0]])
def test_bad_widths(widths):
    with pytest.raises(ValueError, match="widths"):
        RBFNetwork(np.zeros((3, 2)), widths, np.zeros((1, 3)), np.zeros(1))


def test_bad_widths_traced():
    c, w, b = jnp.zeros((3, 2)), jnp.ones((1, 3)), jnp.zeros(1)
    f = eqx.filter_jit(lambda s: RBFNetwork(c, s, w, b)(jnp.zeros(2)))
    assert np.isfinite(f(jnp.asarray(1.0))).all()
    with pytest.raises(Exception, match="widths"):
        jax.block_until_ready(f(jnp.asarray(-1.0)))


def test_bad_shapes():
    with pytest.raises(ValueError, match="widths"):
        RBFNetwork(np.zeros((3, 2)), np.ones(4), np.zeros((1, 3)), np.zeros(1))
    with pytest.raises(ValueError, match="weights"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 4)), np.zeros(1))
    with pytest.raises(ValueError, match="bias"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="centres"):
        RBFNetwork(np.zeros(3), 1.0, np.zeros((1, 3)), np.zeros(1))
    net = rbf_from_centres(np.zeros((3, 2)), 1.0, 2)
    with pytest.raises(ValueError, match="`x`"):
        net(jnp.zeros(3))
    with pytest.raises(ValueError, match="n_outputs"):
        rbf_from_centres(np.zeros((3, 2)), 1.0, 0)


def test_rbf_from_centres():
    net = rbf_from_centres(np.ones((4, 2)), np.full(4, 0.5), 3)
    assert net.weights.shape == (3, 4) and net.bias.shape == (3,)
    assert (net.n_hidden, net.n_inputs, net.n_outputs) == (4, 2, 3)
    np.testing.assert_array_equal(net(jnp.ones(2)), np.zeros(3))


# ---------------------------------------------------------------------------------------
# the optional linear tail y = W φ + A x + b
# ---------------------------------------------------------------------------------------


def test_linear_tail_default_off():
    net = RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(1))
    assert net.linear is None and net.n_features == 3
    assert net.features(jnp.zeros(2), with_bias=True).shape == (4,)
    assert rbf_from_centres(np.zeros((3, 2)), 1.0, 2).linear is None
    tail = rbf_from_centres(np.ones((3, 2)), 1.0, 2, linear=True)
    assert tail.linear.shape == (2, 2) and tail.n_features == 5
    np.testing.assert_array_equal(tail.linear, np.zeros((2, 2)))


def test_linear_tail_hand_computation():
    # centres 0 and 1, σ = 1, x = 0.5: φ = (e^−¼, e^−¼); y = W φ + A x + b.
    net = RBFNetwork([[0.0], [1.0]], 1.0, [[1.0, 2.0]], [0.5], [[4.0]])
    x = jnp.array([0.5])
    np.testing.assert_allclose(net(x), [3 * np.exp(-0.25) + 4 * 0.5 + 0.5], rtol=0, atol=1e-15)
    e = np.exp(-0.25)
    np.testing.assert_allclose(net.features(x), [e, e, 0.5], atol=1e-15)
    np.testing.assert_allclose(net.features(x, with_bias=True), [e, e, 0.5, 1.0], atol=1e-15)


def test_linear_tail_matches_numpy_and_features():
    """The output is [W, A, b] · features(x, with_bias=True): what RLS fits."""
    rng = np.random.default_rng(3)
    base, _ = _random_net(rng, per_unit=True)
    a = rng.normal(size=(2, 3))
    net = eqx.tree_at(lambda n: n.linear, base, a, is_leaf=lambda v: v is None)
    theta = np.concatenate([np.asarray(net.weights), a, np.asarray(net.bias)[:, None]], axis=1)
    for _ in range(5):
        x = rng.normal(size=3)
        y_rbf, _ = _numpy_rbf(x, np.asarray(net.centres), np.asarray(net.widths),
                              np.asarray(net.weights), np.asarray(net.bias))
        np.testing.assert_allclose(net(x), y_rbf + a @ x, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(theta @ net.features(x, with_bias=True), net(x), rtol=1e-13,
                                   atol=1e-14)


def test_linear_tail_jit_vmap_grad():
    rng = np.random.default_rng(4)
    net = RBFNetwork(rng.normal(size=(5, 3)), 1.2, rng.normal(size=(2, 5)), rng.normal(size=2),
                     rng.normal(size=(2, 3)))
    xs = jnp.asarray(rng.normal(size=(7, 3)))
    plain = jnp.stack([net(x) for x in xs])
    np.testing.assert_allclose(eqx.filter_jit(jax.vmap(lambda x: net(x)))(xs), plain, rtol=1e-14)
    # d(Σ y)/dA = 1 xᵀ per output; the Jacobian wrt x gains A
    x = xs[0]
    g = eqx.filter_grad(lambda n: jnp.sum(n(x)))(net)
    np.testing.assert_allclose(g.linear, np.ones((2, 1)) * np.asarray(x)[None], rtol=1e-14)
    no_tail = eqx.tree_at(lambda n: n.linear, net, None)
    np.testing.assert_allclose(jax.jacobian(net)(x), jax.jacobian(no_tail)(x) + net.linear,
                               rtol=1e-12, atol=1e-14)
    # new tail values do not recompile
    f = eqx.filter_jit(eqx.debug.assert_max_traces(lambda n, x: n(x), max_traces=1))
    f(net, x)
    f(eqx.tree_at(lambda n: n.linear, net, 2 * net.linear), x)


def test_linear_tail_bad_shape():
    with pytest.raises(ValueError, match="linear"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(1), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="linear"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(1), np.zeros((2, 2)))


@pytest.mark.parametrize("linear", [False, True])
def test_batch_equals_vmap(linear):
    key = jax.random.key(3)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    net = RBFNetwork(jax.random.normal(k1, (9, 3)), jnp.abs(jax.random.normal(k2, (9,))) + 0.5,
                     jax.random.normal(k3, (2, 9)), jnp.array([0.1, -0.2]),
                     linear=jnp.ones((2, 3)) if linear else None)
    x = jax.random.normal(k4, (40, 3))
    np.testing.assert_allclose(np.asarray(net.batch(x)), np.asarray(jax.vmap(net)(x)),
                               rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda n, x: n.batch(x))(net, x)),
                               np.asarray(jax.vmap(net)(x)), rtol=1e-13, atol=1e-13)
    with pytest.raises(ValueError, match="shape"):
        net.batch(x[:, :2])


# ---------------------------------------------------------------------------------------
# the optional distance metric ‖P (x − c)‖² (generalised RBF)
# ---------------------------------------------------------------------------------------


def test_metric_default_off_and_identity():
    from fdi._models._rbf import with_metric

    rng = np.random.default_rng(5)
    net, _ = _random_net(rng, per_unit=True)
    assert net.metric is None
    for kind, shape in (("full", (3, 3)), ("diag", (3,))):
        m = with_metric(net, kind)
        assert m.metric.shape == shape
        x = rng.normal(size=3)
        np.testing.assert_allclose(m(x), net(x), rtol=1e-14, atol=1e-15)
    with pytest.raises(ValueError, match="kind"):
        with_metric(net, "other")


@pytest.mark.parametrize("kind", ["full", "diag"])
def test_metric_matches_numpy_and_grad(kind):
    rng = np.random.default_rng(6)
    net, (c, s) = _random_net(rng, per_unit=True)
    P = rng.normal(size=(3, 3)) if kind == "full" else rng.uniform(0.5, 2.0, size=3)
    mnet = RBFNetwork(net.centres, net.widths, net.weights, net.bias, None, P)
    for _ in range(3):
        x = rng.normal(size=3)
        z = x[None, :] - c
        z = z @ P.T if kind == "full" else z * P
        phi = np.exp(-(z**2).sum(-1) / s**2)
        np.testing.assert_allclose(mnet(x), np.asarray(net.weights) @ phi + np.asarray(net.bias),
                                   rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(mnet.features(x), phi, rtol=1e-13, atol=1e-15)
    g = eqx.filter_grad(lambda n: jnp.sum(n(x)))(mnet)
    assert g.metric.shape == P.shape and np.all(np.isfinite(g.metric))
    eps, v = 1e-6, rng.normal(size=P.shape)
    f = lambda Q: float(jnp.sum(eqx.tree_at(lambda n: n.metric, mnet, Q)(x)))  # noqa: E731
    fd = (f(P + eps * v) - f(P - eps * v)) / (2 * eps)
    np.testing.assert_allclose(np.sum(np.asarray(g.metric) * v), fd, rtol=1e-6, atol=1e-10)


def test_metric_bad_shape():
    with pytest.raises(ValueError, match="metric"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(1), None, np.eye(3))
    with pytest.raises(ValueError, match="metric"):
        RBFNetwork(np.zeros((3, 2)), 1.0, np.zeros((1, 3)), np.zeros(1), None, np.ones(3))


@pytest.mark.parametrize("kind", ["full", "diag"])
def test_metric_batch_equals_vmap(kind):
    rng = np.random.default_rng(7)
    net, _ = _random_net(rng, per_unit=True)
    P = rng.normal(size=(3, 3)) if kind == "full" else rng.uniform(0.5, 2.0, size=3)
    mnet = RBFNetwork(net.centres, net.widths, net.weights, net.bias, rng.normal(size=(2, 3)), P)
    xs = jnp.asarray(rng.normal(size=(9, 3)))
    np.testing.assert_allclose(mnet.batch(xs), jax.vmap(mnet)(xs), rtol=1e-13, atol=1e-14)
