"""Levenberg–Marquardt through the free run: its Jacobian against forward-mode autodiff and
finite differences, its fit against scipy's least_squares, and the fit lowering the
free-run loss of its RLS start on held-out data (the last two, and the metric case, in
the slow set: each compiles the whole fit)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from jax.flatten_util import ravel_pytree
from synthetic_system import dataset, scaled_mae

import fdi
from fdi._models import _fit_free_run as F
from fdi._models._rbf import with_metric

ALL = ("weights", "bias", "linear", "widths", "centres")


def _tiny(n=120, hidden=3, seed=3):
    """A small model with random centres, per-unit widths, random weights and a zero linear
    tail (no K-means compile), on the synthetic system's data."""
    u, y = dataset(n, seed)
    m = fdi.init_narx(u, y, hidden, key=jax.random.key(0), centres="random", p=1,
                      shared_width=False, width_scale=3.0, weight_scale=0.3, linear=True)
    return u, y, m


@pytest.mark.parametrize(("metric", "horizon"),
                         [(False, 7), pytest.param(True, 1000, marks=pytest.mark.slow)])
def test_jacobian_matches_forward_mode_and_finite_differences(metric, horizon):
    u, y, m = _tiny()
    net = with_metric(m.net, "full") if metric else m.net
    groups = ALL + (("metric",) if metric else ())
    theta, unravel = ravel_pytree(F._groups(net, groups))
    data = F._prepare(m, u, y, "u/y")
    w = jnp.asarray([1.0, 2.0])
    res = jax.jit(lambda t: F._residuals(t, unravel, net, m.spec, data, horizon, w))
    r, jac = jax.jit(lambda t: F._linearised(t, unravel, net, m.spec, data, horizon, w))(theta)
    np.testing.assert_allclose(r, res(theta), rtol=0, atol=1e-14)
    ref = jax.jit(jax.jacfwd(res))(theta)
    np.testing.assert_allclose(jac, ref, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(ref))))
    # central differences along random directions (independent of autodiff)
    rng = np.random.default_rng(0)
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=theta.shape))
        eps = 1e-6
        fd = (res(theta + eps * v) - res(theta - eps * v)) / (2 * eps)
        np.testing.assert_allclose(jac @ v, fd, rtol=0, atol=1e-6 * float(jnp.max(jnp.abs(fd))))


def test_charbonnier_residual_and_slope():
    r = jnp.linspace(-0.05, 0.05, 1001)
    t, slope = F._transform(r, 1e-3)
    np.testing.assert_allclose(t**2, np.sqrt(np.asarray(r) ** 2 + 1e-6) - 1e-3, atol=1e-15)
    np.testing.assert_allclose(slope, jax.vmap(jax.grad(lambda x: F._transform(x, 1e-3)[0]))(r),
                               rtol=1e-12)


@pytest.mark.slow
def test_fit_matches_scipy_least_squares_on_a_tiny_model():
    # two units, output weights, bias and tail only: both solvers from the same start to
    # convergence on the full free-run residuals
    u, y, m = _tiny(n=100, hidden=2)
    groups = ("weights", "bias", "linear")
    fitted, rec = fdi.fit_free_run(m, u, y, horizons=(None,), iterations=(60,), train=groups,
                                   acceleration=False)
    theta0, unravel = ravel_pytree(F._groups(m.net, groups))
    data = F._prepare(m, u, y, "u/y")
    w = jnp.ones(2)
    res = jax.jit(lambda t: F._residuals(t, unravel, m.net, m.spec, data, 10**6, w))
    jac = jax.jit(jax.jacfwd(lambda t: F._residuals(t, unravel, m.net, m.spec, data, 10**6, w)))
    ref = scipy.optimize.least_squares(lambda t: np.asarray(res(t)), np.asarray(theta0),
                                       jac=lambda t: np.asarray(jac(t)), method="lm",
                                       xtol=1e-15, ftol=1e-15, gtol=1e-15)
    ours = ravel_pytree(F._groups(fitted.net, groups))[0]
    n_res = data.target.size
    assert float(rec.loss[-1]) < 0.5 * float(jnp.mean(res(theta0) ** 2))  # below its start
    assert float(rec.loss[-1]) == pytest.approx(2 * ref.cost / n_res, rel=1e-8)
    np.testing.assert_allclose(ours, ref.x, rtol=1e-5, atol=1e-7)


@pytest.mark.slow
def test_fit_lowers_the_free_run_error_of_its_rls_start():
    (u, y), (u_v, y_v), (u_t, y_t) = dataset(600, 0), dataset(300, 1), dataset(300, 2)
    m0 = fdi.fit_narx_rls(u, y, 6, key=jax.random.key(0), mu=1.0, width_scale=3.0,
                          n_init=1, linear=True)
    m, rec = fdi.fit_free_run(m0, u, y, validation=(u_v, y_v), horizons=(20, None),
                              iterations=(3, 12))
    loss = np.asarray(rec.loss)
    assert np.all(np.diff(loss[3:]) <= 0)  # monotone at one horizon (steps only kept if lower)
    assert int(rec.best_iteration) > 0 and float(rec.validation[-1]) < float(
        rec.start_validation)
    mae0 = scaled_mae(m0, y_t, fdi.predict_independent(m0, u_t, y_t)).mean()
    mae = scaled_mae(m, y_t, fdi.predict_independent(m, u_t, y_t)).mean()
    assert mae < 0.7 * mae0, (mae, mae0)
    assert m.net.widths.shape == (6,) and bool(jnp.all(m.net.widths > 0))


def test_bad_input():
    u, y, m = _tiny(n=60, hidden=2)
    with pytest.raises(ValueError, match="`train`"):
        fdi.fit_free_run(m, u, y, train=("weight",))
    with pytest.raises(ValueError, match="`horizons` and `iterations`"):
        fdi.fit_free_run(m, u, y, horizons=(10, None), iterations=(3,))
    with pytest.raises(ValueError, match="`horizons` entries"):
        fdi.fit_free_run(m, u, y, horizons=(0,), iterations=(3,))
    with pytest.raises(ValueError, match="`damping`"):
        fdi.fit_free_run(m, u, y, damping=0.0)
    with pytest.raises(ValueError, match="`l1_scale`"):
        fdi.fit_free_run(m, u, y, l1_scale=-1.0)
    with pytest.raises(ValueError, match="`output_weights`"):
        fdi.fit_free_run(m, u, y, output_weights=(1.0, -1.0))
    with pytest.raises(ValueError, match="validation"):
        fdi.fit_free_run(m, u, y, validation=(u[:, :1], y))
