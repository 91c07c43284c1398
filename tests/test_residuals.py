"""Residuals (eq. 15), the low-pass filter (eq. 16) and the norm (eq. 17) against hand values."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi


def test_residual_is_difference():
    y = np.array([[1.0, 2.0], [3.0, 5.0]])
    y_hat = np.array([[0.5, 2.5], [3.0, 4.0]])
    np.testing.assert_array_equal(fdi.residual(y, y_hat), [[0.5, -0.5], [0.0, 1.0]])


def test_residual_shape_mismatch():
    with pytest.raises(ValueError, match="y and y_hat"):
        fdi.residual(np.zeros((5, 4)), np.zeros((5, 3)))


def test_filter_hand_values():
    # mu = 0.5, e = [2, 4, -2], e_f(-1) = 0:
    # e_f(0) = 0.5*0 + 0.5*2 = 1; e_f(1) = 0.5*1 + 0.5*4 = 2.5; e_f(2) = 1.25 - 1 = 0.25.
    out = fdi.low_pass_filter(jnp.array([2.0, 4.0, -2.0]), 0.5)
    np.testing.assert_allclose(out, [1.0, 2.5, 0.25], rtol=0, atol=1e-15)


@pytest.mark.parametrize("mu", [0.0, 0.3, 0.9, 0.99])
def test_filter_closed_forms(mu):
    k = np.arange(60)
    # Step response from rest: e_f(k) = 1 - mu^(k+1).
    step = fdi.low_pass_filter(jnp.ones(60), mu)
    np.testing.assert_allclose(step, 1 - mu ** (k + 1), rtol=1e-12, atol=1e-15)
    # Impulse response: e_f(k) = (1 - mu) mu^k.
    imp = fdi.low_pass_filter(jnp.zeros(60).at[0].set(1.0), mu)
    np.testing.assert_allclose(imp, (1 - mu) * mu**k, rtol=1e-12, atol=1e-300)
    # Free decay from e_f(-1) = c: e_f(k) = c mu^(k+1).
    dec = fdi.low_pass_filter(jnp.zeros(60), mu, init=2.0)
    np.testing.assert_allclose(dec, 2.0 * mu ** (k + 1), rtol=1e-12, atol=1e-300)


def test_filter_mu_zero_is_identity():
    e = np.random.default_rng(0).normal(size=(30, 4))
    np.testing.assert_array_equal(fdi.low_pass_filter(e, 0.0), e)


def test_filter_per_channel_mu_and_init():
    k = np.arange(20)
    mu = np.array([0.5, 0.9])
    out = fdi.low_pass_filter(jnp.ones((20, 2)), mu, init=np.array([1.0, 0.0]))
    # Channel 0 starts settled at 1 and stays there; channel 1 is the plain step response.
    np.testing.assert_allclose(out[:, 0], 1.0, rtol=1e-15)
    np.testing.assert_allclose(out[:, 1], 1 - 0.9 ** (k + 1), rtol=1e-12)


def test_filter_jit_vmap_grad():
    rng = np.random.default_rng(1)
    e = rng.normal(size=(3, 40, 4))  # three scenarios
    ref = np.stack([fdi.low_pass_filter(x, 0.8) for x in e])
    np.testing.assert_allclose(jax.jit(fdi.low_pass_filter)(e[0], 0.8), ref[0], rtol=1e-13)
    batched = jax.jit(jax.vmap(fdi.low_pass_filter, in_axes=(0, None)))(e, 0.8)
    np.testing.assert_allclose(batched, ref, rtol=1e-13)
    # vmap over mu.
    mus = jnp.array([0.1, 0.5, 0.9])
    over_mu = jax.vmap(lambda m: fdi.low_pass_filter(jnp.ones(10), m))(mus)
    np.testing.assert_allclose(over_mu, 1 - mus[:, None] ** (np.arange(10) + 1), rtol=1e-12)
    # grad in mu of the step response at k: d/dmu (1 - mu^(k+1)) = -(k+1) mu^k.
    g = jax.grad(lambda m: fdi.low_pass_filter(jnp.ones(10), m)[-1])(0.7)
    np.testing.assert_allclose(g, -10 * 0.7**9, rtol=1e-12)
    # ... and against central finite differences on random data.
    f = lambda m: jnp.sum(fdi.low_pass_filter(e[0], m) ** 2)
    h = 1e-6
    fd = (f(0.6 + h) - f(0.6 - h)) / (2 * h)
    np.testing.assert_allclose(jax.grad(f)(0.6), fd, rtol=1e-7)


def test_filter_does_not_retrace_for_new_mu():
    @eqx.filter_jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def run(e, mu):
        return fdi.low_pass_filter(e, mu)

    e = jnp.ones((8, 4))
    for mu in (0.1, 0.5, 0.9):
        run(e, jnp.asarray(mu))


@pytest.mark.parametrize("mu", [1.0, -0.1, 1.5, [0.5, 1.0]])
def test_filter_bad_mu(mu):
    with pytest.raises(ValueError, match="mu must be in"):
        fdi.low_pass_filter(jnp.ones((5, 2)), mu)


def test_filter_bad_mu_traced():
    with pytest.raises(eqx.EquinoxRuntimeError, match="mu must be in"):
        eqx.filter_jit(fdi.low_pass_filter)(jnp.ones(5), jnp.asarray(1.5))


def test_norm_hand_values():
    e_f = np.array([[3.0, 4.0], [0.0, -2.0]])
    np.testing.assert_allclose(fdi.residual_norm(e_f), [5.0, 2.0])
    # Weights (2, 0.5): sqrt((2*3)^2 + (0.5*4)^2) = sqrt(40); sqrt(0 + 1) = 1.
    np.testing.assert_allclose(fdi.residual_norm(e_f, weights=[2.0, 0.5]), [np.sqrt(40), 1.0])


def test_norm_bad_inputs():
    with pytest.raises(ValueError, match="weights must have shape"):
        fdi.residual_norm(np.ones((3, 4)), weights=np.ones(3))
    with pytest.raises(ValueError, match="weights must be in"):
        fdi.residual_norm(np.ones((3, 2)), weights=[1.0, -1.0])
    with pytest.raises(ValueError, match="e_f must have shape"):
        fdi.residual_norm(np.ones(3))


def test_compute_residuals_pipeline():
    # A constant offset d on each channel: e = d, e_f(k) = d (1 - mu^(k+1)), eps = |d| (...).
    n, mu = 25, 0.8
    d = np.array([0.3, -0.4, 0.0, 1.2])
    y_hat = np.random.default_rng(2).normal(size=(n, 4))
    r = fdi.compute_residuals(y_hat + d, y_hat, mu=mu)
    gain = 1 - mu ** (np.arange(n) + 1)
    np.testing.assert_allclose(r.raw, np.broadcast_to(d, (n, 4)), atol=1e-14)
    np.testing.assert_allclose(r.filtered, gain[:, None] * d, atol=1e-14)
    np.testing.assert_allclose(r.norm, gain * np.linalg.norm(d), atol=1e-14)
    # jit and vmap over scenarios.
    ys = np.stack([y_hat + d, y_hat - d])
    rb = jax.jit(jax.vmap(lambda y, yh: fdi.compute_residuals(y, yh, mu=mu)))(ys, ys * 0 + y_hat)
    np.testing.assert_allclose(rb.norm[1], r.norm, atol=1e-14)
    np.testing.assert_allclose(rb.filtered[1], -r.filtered, atol=1e-14)
    with pytest.raises(ValueError, match="samples, outputs"):
        fdi.compute_residuals(np.ones(5), np.ones(5), mu=0.5)
