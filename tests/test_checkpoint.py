"""Checkpointed and linearised reverse mode through the closed loop and the RBF free run:
the same gradient as the plain scan, and central finite differences (float64)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import fdi
import mvem_jax as mj
from mvem_jax._checkpoint import linearised_scan

N_SHORT = 40


def _closed_loop_loss(n, every):
    P = mj.EngineParams()
    C = mj.default_controller(P)
    sched = mj.make_schedule("prbs", jax.random.key(3), n)
    flat, unravel = ravel_pytree(P)

    def loss(theta):
        tr = mj.simulate_closed_loop(unravel(theta), C, sched.throttle_deg,
                                     fuel_offset_kg_s=sched.fuel_offset_kg_s, dt=0.1,
                                     checkpoint_every=every)
        return jnp.mean((tr.y_meas[:, 3] - 14.7) ** 2) + jnp.mean(tr.y_meas[:, 0] ** 2) * 1e-6

    return loss, flat


def _directional_fd(loss, theta, direction, rel_step=1e-6):
    h = rel_step
    return (loss(theta + h * direction) - loss(theta - h * direction)) / (2 * h)


def test_checkpointed_scan_matches_scan_values_and_gradient():
    """The helper itself on a small nonlinear recurrence, block lengths that do and do
    not divide the length, against `lax.scan` and a hand-written plain scan."""
    xs = jnp.linspace(0.0, 1.0, 23)

    def body(c, x):
        c = jnp.sin(c) * 0.9 + x * c + 0.1
        return c, c ** 2

    def run(every, a):
        c, ys = mj.checkpointed_scan(body, a, xs, every)
        return c + ys.sum()

    ref = float(run(None, 0.3))
    g_ref = float(jax.grad(lambda a: run(None, a))(0.3))
    for every in (1, 4, 5, 23, 100, "sqrt"):
        assert float(run(every, 0.3)) == pytest.approx(ref, rel=1e-15)
        assert float(jax.grad(lambda a: run(every, a))(0.3)) == pytest.approx(g_ref, rel=1e-13)
    with pytest.raises(ValueError, match="checkpoint_every"):
        mj.checkpointed_scan(body, 0.3, xs, 0)
    with pytest.raises(ValueError, match="checkpoint_every"):
        mj.checkpointed_scan(body, 0.3, xs, "log")


def _toy_loop(w, a, xs, every):
    """A nonlinear recurrence with a bool in the carry and an int among the outputs."""
    def body(c, x):
        p, q, flag = c
        p2 = jnp.sin(p) * 0.9 + x * q * w + 0.1
        q2 = jnp.cos(q) * 0.5 + p * w
        return (p2, q2, flag | (p2 > 0.5)), (p2 ** 2, jnp.int32(1), jnp.stack([q2 * x, p2]))

    c0 = (a, jnp.asarray(0.2), jnp.array(False))
    if every is None:
        (p, q, flag), ys = jax.lax.scan(body, c0, xs)
    else:
        (p, q, flag), ys = linearised_scan(body, c0, xs, every)
    return p + q + ys[0].sum() + (ys[2] ** 2).sum() + ys[1].sum() + flag


def test_linearised_scan_matches_scan_values_and_derivatives():
    """Values bit for bit; grad, jacfwd, vmap of grad and the Hessian against the plain
    scan, block lengths that do and do not divide the length (each transform under `jit`:
    traced eagerly, the derivative of the custom rule costs several times its compile)."""
    xs = jnp.linspace(0.0, 1.0, 23)
    run = lambda every, w, a: _toy_loop(w, a, xs, every)

    def derivatives(every):
        f = lambda w, a: run(every, w, a)
        return jax.jit(lambda w, a: (f(w, a), jax.grad(f, argnums=(0, 1))(w, a),
                                     jax.jacfwd(f, argnums=(0, 1))(w, a)))(0.7, 0.3)

    v_ref, g_ref, j_ref = derivatives(None)
    for every in (1, 5, 23, 100):
        v, g, j = derivatives(every)
        assert float(v) == float(v_ref)
        for x, r in zip(g + j, g_ref + j_ref):
            assert float(x) == pytest.approx(float(r), rel=1e-13)
    ws = jnp.array([0.5, 0.7])
    np.testing.assert_allclose(
        jax.jit(jax.vmap(jax.grad(lambda w: run(5, w, 0.3))))(ws),
        jax.jit(jax.vmap(jax.grad(lambda w: run(None, w, 0.3))))(ws), rtol=1e-13)
    assert float(jax.jit(jax.hessian(lambda w: run(5, w, 0.3)))(0.7)) == pytest.approx(
        float(jax.jit(jax.hessian(lambda w: run(None, w, 0.3)))(0.7)), rel=1e-12)
    # a wrong derivative would not pass: central differences
    fd = (run(None, 0.7 + 1e-6, 0.3) - run(None, 0.7 - 1e-6, 0.3)) / 2e-6
    assert float(g[0]) == pytest.approx(float(fd), rel=1e-7)


@pytest.mark.slow  # three derivative compiles of the closed loop: ~1-2 min idle
def test_closed_loop_gradient_all_params_checkpointed_equals_plain_and_fd():
    loss_ck, theta = _closed_loop_loss(N_SHORT, "sqrt")
    loss_plain, _ = _closed_loop_loss(N_SHORT, None)
    g_ck = jax.jit(jax.grad(loss_ck))(theta)
    g_plain = jax.jit(jax.grad(loss_plain))(theta)
    assert float(loss_ck(theta)) == float(loss_plain(theta))
    np.testing.assert_allclose(g_ck, g_plain, rtol=1e-12,
                               atol=1e-12 * float(jnp.max(jnp.abs(g_plain))))
    # directional derivatives along parameter-scaled random directions against central
    # differences of the un-differentiated loss
    f = jax.jit(loss_plain)
    rng = np.random.default_rng(0)
    scale = jnp.where(theta == 0, 1e-6, jnp.abs(theta))
    for _ in range(3):
        v = jnp.asarray(rng.standard_normal(theta.shape)) * scale
        fd = _directional_fd(f, theta, v)
        assert float(g_ck @ v) == pytest.approx(float(fd), rel=1e-6)
    # single parameters: the three with the largest relative effect on the loss
    for i in np.argsort(-np.abs(np.asarray(g_plain * theta)))[:3]:
        e = jnp.zeros_like(theta).at[i].set(theta[i])
        assert float(g_ck[i] * theta[i]) == pytest.approx(float(_directional_fd(f, theta, e)),
                                                          rel=1e-6)
    # forward mode through the default (linearised) loop
    v = jnp.asarray(rng.standard_normal(theta.shape)) * scale
    _, jv = jax.jit(lambda t, v: jax.jvp(loss_ck, (t,), (v,)))(theta, v)
    assert float(jv) == pytest.approx(float(g_plain @ v), rel=1e-10)


def _rbf_problem(n):
    P = mj.EngineParams()
    C = mj.default_controller(P)
    sched = mj.make_schedule("prbs", jax.random.key(1), n)
    tr = mj.simulate_closed_loop(P, C, sched.throttle_deg,
                                 fuel_offset_kg_s=sched.fuel_offset_kg_s, dt=0.1)
    u = jnp.stack([tr.throttle_deg, tr.fuel_kg_s], axis=1)
    model = fdi.init_narx(u, tr.y_meas, hidden=15, key=jax.random.key(0), centres="random")
    return model, u, tr.y_meas


@pytest.mark.slow  # three gradient compiles of the free run
def test_rbf_free_run_gradient_all_params_checkpointed_equals_plain_and_fd():
    model, u, y = _rbf_problem(120)
    params, static = eqx.partition(model.net, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)

    def loss(theta, checkpoint):
        m = eqx.tree_at(lambda m: m.net, model, eqx.combine(unravel(theta), static))
        return fdi.simulation_loss(m, u, y, loss="full", checkpoint=checkpoint)

    g_ck = jax.jit(jax.grad(lambda t: loss(t, True)))(flat)
    g_plain = jax.jit(jax.grad(lambda t: loss(t, False)))(flat)
    np.testing.assert_allclose(g_ck, g_plain, rtol=1e-12,
                               atol=1e-12 * float(jnp.max(jnp.abs(g_plain))))
    f = jax.jit(lambda t: loss(t, False))
    rng = np.random.default_rng(1)
    for _ in range(3):
        v = jnp.asarray(rng.standard_normal(flat.shape))
        fd = _directional_fd(f, flat, v, rel_step=1e-6)
        assert float(g_ck @ v) == pytest.approx(float(fd), rel=1e-6)


@pytest.mark.slow  # the 2070-sample gradient compiles for about a minute
def test_closed_loop_gradient_2070_samples_checkpointed_equals_plain_and_fd():
    loss_ck, theta = _closed_loop_loss(2070, "sqrt")
    loss_plain, _ = _closed_loop_loss(2070, None)
    g_ck = jax.jit(jax.grad(loss_ck))(theta)
    g_plain = jax.jit(jax.grad(loss_plain))(theta)
    np.testing.assert_allclose(g_ck, g_plain, rtol=1e-12,
                               atol=1e-12 * float(jnp.max(jnp.abs(g_plain))))
    f = jax.jit(loss_plain)
    v = jnp.asarray(np.random.default_rng(2).standard_normal(theta.shape)) * jnp.where(
        theta == 0, 1e-6, jnp.abs(theta))
    assert float(g_ck @ v) == pytest.approx(float(_directional_fd(f, theta, v)), rel=1e-6)
