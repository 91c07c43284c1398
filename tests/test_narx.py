"""Scaling, NARX regressors, and the dependent / independent RBF models trained by RLS,
on a synthetic 2-input 2-output nonlinear dynamic system simulated in NumPy."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic_system import _ras, dataset, scaled_mae, simulate  # noqa: F401

import fdi
from fdi import (
    MinMaxScaler,
    RegressorSpec,
    build_regressors,
    fit_narx_rls,
    fit_scaler,
    predict_dependent,
    predict_independent,
    stack_columns,
)

# ---------------------------------------------------------------------------------------
# the test system
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data():
    return dataset(2070, 0), dataset(800, 1)


@pytest.fixture(scope="module")
def model(data):
    (u, y), _ = data
    return fit_narx_rls(u, y, hidden=15, mu=1.0, width_scale=4.0, key=jax.random.key(0))


# ---------------------------------------------------------------------------------------
# scaling
# ---------------------------------------------------------------------------------------


def test_scaler():
    x = np.array([[0.0, 5.0, 2.0], [10.0, 7.0, 2.0], [5.0, 6.0, 2.0]])
    s = fit_scaler(x)
    z = s.transform(x)
    np.testing.assert_allclose(z[:, 0], [0.0, 1.0, 0.5])
    np.testing.assert_allclose(z[:, 1], [0.0, 1.0, 0.5])
    np.testing.assert_array_equal(z[:, 2], 0.0)  # constant column: 0, no division by 0
    np.testing.assert_allclose(s.inverse(z), x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(s.transform(x[0]), z[0])  # one sample
    assert np.isfinite(jax.grad(lambda a: s.transform(a).sum())(jnp.asarray(x))).all()
    np.testing.assert_allclose(eqx.filter_jit(s.transform)(x), z)
    with pytest.raises(ValueError, match="`x` must be finite"):
        fit_scaler(np.array([[0.0], [np.nan]]))
    with pytest.raises(ValueError, match="2-D"):
        fit_scaler(np.zeros(3))
    with pytest.raises(ValueError, match="hi"):
        MinMaxScaler(np.ones(2), np.zeros(2))


# ---------------------------------------------------------------------------------------
# regressors
# ---------------------------------------------------------------------------------------


def test_presets():
    text, p16 = RegressorSpec.preset("paper_text"), RegressorSpec.preset("paper_16")
    assert text.n_regressors(2, 4) == 10 and text.max_lag == 2
    assert p16.n_regressors(2, 4) == 16 and p16.max_lag == 3
    assert fdi._models._regressors.as_spec("paper_16") == p16
    with pytest.raises(ValueError, match="spec"):
        RegressorSpec.preset("paper_17")
    with pytest.raises(ValueError, match="output_lags"):
        RegressorSpec((1,), (0, 1))
    with pytest.raises(ValueError, match="output_lags"):
        RegressorSpec((1,), ())
    with pytest.raises(ValueError, match="input_lags"):
        RegressorSpec((-1,), (1,))
    with pytest.raises(ValueError, match="input_lags"):
        RegressorSpec((1, 1), (1,))


def test_build_regressors_against_loop():
    rng = np.random.default_rng(0)
    u, y = rng.normal(size=(30, 2)), rng.normal(size=(30, 3))
    spec = RegressorSpec((0, 2), (1, 3))
    x, t = build_regressors(spec, u, y)
    rows = [np.concatenate([u[k], u[k - 2], y[k - 1], y[k - 3]]) for k in range(3, 30)]
    np.testing.assert_array_equal(x, np.stack(rows))
    np.testing.assert_array_equal(t, y[3:])
    with pytest.raises(ValueError, match="same number of samples"):
        build_regressors(spec, u, y[:-1])
    with pytest.raises(ValueError, match="largest lag"):
        build_regressors(spec, u[:3], y[:3])


def test_stack_columns():
    data = {"throttle_deg": np.arange(3.0), "fuel_kg_s": np.ones(3), "speed_rpm": np.zeros(3)}
    np.testing.assert_array_equal(
        stack_columns(data, fdi.DEFAULT_INPUT_COLUMNS), np.stack([np.arange(3.0), np.ones(3)], 1)
    )
    with pytest.raises(ValueError, match=r"missing the column\(s\) \['pressure_bar'"):
        stack_columns(data, fdi.DEFAULT_OUTPUT_COLUMNS)
    with pytest.raises(ValueError, match="column `fuel_kg_s`"):
        stack_columns(
            {"throttle_deg": np.zeros(3), "fuel_kg_s": np.zeros(4)}, ["throttle_deg", "fuel_kg_s"]
        )


# ---------------------------------------------------------------------------------------
# dependent and independent models
# ---------------------------------------------------------------------------------------


def _numpy_free_run(model, u, y_init):
    """A plain NumPy re-implementation of the free run (paper_text lags)."""
    c = np.asarray(model.net.centres)
    s, w, b = float(model.net.widths), np.asarray(model.net.weights), np.asarray(model.net.bias)
    ul, us = np.asarray(model.u_scaler.lo), np.asarray(model.u_scaler.span)
    yl, ys = np.asarray(model.y_scaler.lo), np.asarray(model.y_scaler.span)
    uz = (u - ul) / us
    yz = list((y_init[:2] - yl) / ys)
    for k in range(2, u.shape[0]):
        x = np.concatenate([uz[k - 1], yz[k - 1], yz[k - 2]])
        phi = np.exp(-((x[None] - c) ** 2).sum(-1) / s**2)
        yz.append(w @ phi + b)
    return np.array(yz) * ys + yl


def test_predictions_against_reference(model, data):
    _, (u, y) = data
    ind = predict_independent(model, u, y)
    np.testing.assert_allclose(ind, _numpy_free_run(model, u, y), rtol=1e-12, atol=1e-12)
    # only the first max_lag outputs are used
    np.testing.assert_array_equal(predict_independent(model, u, y[:2]), ind)
    np.testing.assert_array_equal(ind[:2], y[:2])

    dep = predict_dependent(model, u, y)
    x, _ = build_regressors("paper_text", model.u_scaler.transform(u), model.y_scaler.transform(y))
    ref = model.y_scaler.inverse(jax.vmap(model.net)(x))
    np.testing.assert_allclose(dep[2:], ref, rtol=1e-13)
    np.testing.assert_array_equal(dep[:2], y[:2])


def test_rls_model_quality(model, data):
    _, (u, y) = data
    mae_ind = scaled_mae(model, y, predict_independent(model, u, y))
    mae_dep = scaled_mae(model, y, predict_dependent(model, u, y))
    print(f"held-out scaled MAE, 15 units, RLS mu=1: free run {mae_ind}, one step {mae_dep}")
    assert np.all(mae_ind < 0.03) and np.all(mae_dep < 0.015)


def test_independent_ignores_output_fault(model, data):
    """Paper Figs. 9/10: a +10 % output sensor fault over a window. The dependent model
    follows it (so its residual hides part of the fault); the independent model is
    untouched (its residual is exactly the fault)."""
    _, (u, y) = data
    y_f = y.copy()
    win = slice(300, 500)
    y_f[win] *= 1.1
    fault = np.abs(y_f - y)[win].mean(0)

    ind, ind_f = predict_independent(model, u, y), predict_independent(model, u, y_f)
    np.testing.assert_array_equal(ind_f, ind)  # insensitive, bit for bit
    dep, dep_f = predict_dependent(model, u, y), predict_dependent(model, u, y_f)
    follow = np.abs(dep_f - dep)[win].mean(0)
    print(f"fault size {fault}, dependent prediction moved by {follow}")
    assert np.all(follow > 0.5 * fault)  # the dependent model follows the fault
    # residual change: all of the fault for the independent model, much less for the
    # dependent one
    d_res_dep = np.abs((y_f - dep_f) - (y - dep))[win].mean(0)
    assert np.all(d_res_dep < 0.6 * fault)
    # and the dependent model forgets the fault once the measurements are healthy again
    np.testing.assert_array_equal(dep_f[win.stop + 2 :], dep[win.stop + 2 :])


def test_transforms(model, data):
    _, (u, y) = data
    plain = predict_independent(model, u, y)
    jitted = eqx.filter_jit(predict_independent)
    np.testing.assert_allclose(jitted(model, u, y), plain, rtol=1e-13)
    # vmap over scenarios
    us = jnp.stack([u, u[::-1], 0.5 * u])
    ys = jnp.stack([y, y[::-1], y])
    batched = jax.vmap(predict_independent, in_axes=(None, 0, 0))(model, us, ys)
    for i in range(3):
        np.testing.assert_allclose(batched[i], predict_independent(model, us[i], ys[i]), rtol=1e-12)
    jv = eqx.filter_jit(jax.vmap(predict_dependent, in_axes=(None, 0, 0)))(model, us, ys)
    np.testing.assert_allclose(jv[0], predict_dependent(model, u, y), rtol=1e-12)
    # grad through the free run
    g = eqx.filter_grad(lambda m: jnp.sum(predict_independent(m, u, y) ** 2))(model)
    assert np.all(np.isfinite(g.net.weights)) and np.any(g.net.weights != 0)
    # new parameter values do not recompile
    f = eqx.filter_jit(eqx.debug.assert_max_traces(predict_independent, max_traces=1))
    f(model, u, y)
    f(eqx.tree_at(lambda m: m.net.weights, model, 2 * model.net.weights), u, y)


def test_paper_defaults_and_16(data):
    (u, y), (uv, yv) = data
    m = fit_narx_rls(u, y, key=jax.random.key(1))  # paper: 15 units, μ 0.98, P0 1e8
    assert m.net.n_hidden == 15 and m.net.widths.shape == ()
    assert np.all(np.isfinite(predict_independent(m, uv, yv)))
    m16 = fit_narx_rls(u, y, spec="paper_16", mu=1.0, width_scale=4.0, key=jax.random.key(0))
    assert m16.net.n_inputs == RegressorSpec.preset("paper_16").n_regressors(2, 2)
    mae = scaled_mae(m16, yv, predict_independent(m16, uv, yv))
    print(f"paper_16 lags, free-run MAE {mae}")
    assert np.all(mae < 0.05)


def test_bad_inputs(model, data):
    (u, y), _ = data
    key = jax.random.key(0)
    with pytest.raises(ValueError, match="need at least hidden"):
        fit_narx_rls(u[:12], y[:12], hidden=15, key=key)
    y_nan = y.copy()
    y_nan[10, 1] = np.nan
    with pytest.raises(ValueError, match="`y` must be finite"):
        fit_narx_rls(u, y_nan, key=key)
    u_inf = u.copy()
    u_inf[5, 0] = np.inf
    with pytest.raises(ValueError, match="`u` must be finite"):
        fit_narx_rls(u_inf, y, key=key)
    with pytest.raises(ValueError, match="`u` must be finite"):
        predict_independent(model, u_inf, y)
    with pytest.raises(ValueError, match="`y` must be finite"):
        predict_dependent(model, u, y_nan)
    with pytest.raises(ValueError, match=r"`mu`.*\(0, 1\]"):
        fit_narx_rls(u, y, mu=1.5, key=key)
    with pytest.raises(ValueError, match="`p0`"):
        fit_narx_rls(u, y, p0=0.0, key=key)
    with pytest.raises(ValueError, match="`hidden`"):
        fit_narx_rls(u, y, hidden=1, key=key)
    with pytest.raises(ValueError, match="`spec`"):
        fit_narx_rls(u, y, spec="paper_99", key=key)
    with pytest.raises(ValueError, match="width_scale"):
        fit_narx_rls(u, y, width_scale=0.0, key=key)
    # a dataset without the columns the model needs
    with pytest.raises(ValueError, match="needs 2 input column"):
        predict_independent(model, u[:, :1], y)
    with pytest.raises(ValueError, match="needs 2 output column"):
        predict_dependent(model, u, np.concatenate([y, y], 1))
    with pytest.raises(ValueError, match="more than the largest lag"):
        predict_independent(model, u[:2], y[:2])
    with pytest.raises(ValueError, match="`y_init` has 1 rows"):
        predict_independent(model, u, y[:1])
    with pytest.raises(ValueError, match="same number of samples"):
        predict_dependent(model, u, y[:-1])
    with pytest.raises(ValueError, match="same number of samples"):
        fit_narx_rls(u, y[:-1], key=key)


# ---------------------------------------------------------------------------------------
# the optional linear tail
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tail_model(data):
    (u, y), _ = data
    return fit_narx_rls(u, y, hidden=15, mu=1.0, width_scale=4.0, key=jax.random.key(0),
                        linear=True)


def test_linear_tail_default_off(model):
    assert model.net.linear is None


def test_linear_tail_rls_matches_lstsq(tail_model, data):
    """RLS with μ = 1 solves one linear problem for W, A and b on [φ; x; 1]: batch least
    squares with RLS's prior, min ‖Φθ − T‖² + ‖θ − w0‖²/P0 (P0 = 1e8, w0 = 1e-6: the
    defaults), and close to plain least squares (the prior matters a little here because
    wide units make φ, x and 1 nearly collinear)."""
    (u, y), _ = data
    m = tail_model
    assert m.net.linear.shape == (2, m.net.n_inputs)
    x, t = build_regressors("paper_text", m.u_scaler.transform(u), m.y_scaler.transform(y))
    phi = np.asarray(jax.vmap(lambda r: m.net.features(r, with_bias=True))(x))
    assert phi.shape[1] == 15 + m.net.n_inputs + 1
    t = np.asarray(t)
    n = phi.shape[1]
    reg = np.sqrt(1e-8)  # 1/sqrt(P0)
    theta, *_ = np.linalg.lstsq(np.vstack([phi, reg * np.eye(n)]),
                                np.vstack([t, reg * np.full((n, t.shape[1]), 1e-6)]), rcond=None)
    np.testing.assert_allclose(jax.vmap(m.net)(x), phi @ theta, atol=1e-8)
    plain, *_ = np.linalg.lstsq(phi, t, rcond=None)
    np.testing.assert_allclose(jax.vmap(m.net)(x), phi @ plain, atol=1e-4)
    # the network's own parameters reproduce [W, A, b] · [φ; x; 1]
    w = np.concatenate([m.net.weights, m.net.linear, m.net.bias[:, None]], axis=1)
    np.testing.assert_allclose(jax.vmap(m.net)(x), phi @ w.T, rtol=1e-12, atol=1e-12)


def test_linear_tail_free_run_reference(tail_model, data):
    _, (u, y) = data
    m = tail_model
    c, a = np.asarray(m.net.centres), np.asarray(m.net.linear)
    s, w, b = float(m.net.widths), np.asarray(m.net.weights), np.asarray(m.net.bias)
    uz = np.asarray(m.u_scaler.transform(u))
    yl, ys = np.asarray(m.y_scaler.lo), np.asarray(m.y_scaler.span)
    yz = list((y[:2] - yl) / ys)
    for k in range(2, u.shape[0]):
        x = np.concatenate([uz[k - 1], yz[k - 1], yz[k - 2]])
        yz.append(w @ np.exp(-((x[None] - c) ** 2).sum(-1) / s**2) + a @ x + b)
    np.testing.assert_allclose(predict_independent(m, u, y), np.array(yz) * ys + yl,
                               rtol=1e-12, atol=1e-12)


def test_linear_tail_helps_a_near_linear_system(model, tail_model, data):
    """The test system is mostly linear in its lags: the tail cuts the free-run error."""
    _, (u, y) = data
    plain = scaled_mae(model, y, predict_independent(model, u, y))
    tail = scaled_mae(tail_model, y, predict_independent(tail_model, u, y))
    print(f"free-run MAE without tail {plain}, with tail {tail}")
    assert np.all(tail < plain)


def test_linear_tail_grad_and_init(tail_model, data):
    (u, y), _ = data
    g = eqx.filter_grad(lambda m: fdi.simulation_loss(m, u, y, loss="truncated", window=50))(
        tail_model)
    assert np.all(np.isfinite(g.net.linear)) and np.any(g.net.linear != 0)
    m0 = fdi.init_narx(u, y, 15, key=jax.random.key(2), linear=True)
    assert m0.net.linear.shape == (2, m0.net.n_inputs)
    np.testing.assert_array_equal(m0.net.linear, 0.0)
    assert fdi.init_narx(u, y, 15, key=jax.random.key(2)).net.linear is None
    with pytest.raises(ValueError, match=r"hidden \+ regressors \+ 1"):
        fit_narx_rls(u[:16], y[:16], hidden=10, key=jax.random.key(0), linear=True)


def test_linear_tail_save_load(tail_model, model, tmp_path):
    import json

    p = fdi.save_model(tmp_path / "tail.eqx", tail_model, {"linear": True})
    back, hyper = fdi.load_model(p)
    assert hyper == {"linear": True}
    for x, z in zip(jax.tree_util.tree_leaves(tail_model), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(x, z)
        assert x.dtype == z.dtype
    # a side-car written before the tail existed (no "linear" key) loads as no tail
    p = fdi.save_model(tmp_path / "plain.eqx", model)
    side = tmp_path / "plain.eqx.json"
    meta = json.loads(side.read_text())
    assert meta["structure"].pop("linear") is False
    side.write_text(json.dumps(meta))
    back, _ = fdi.load_model(p)
    assert back.net.linear is None
    np.testing.assert_array_equal(back.net.weights, model.net.weights)


def test_presets_fill_unset_settings(data):
    (u, y), (uv, yv) = data
    key = jax.random.key(0)
    m = fit_narx_rls(u, y, hidden=10, key=key, preset="pipeline", n_init=1)
    ref = fit_narx_rls(u, y, hidden=10, key=key, mu=1.0, width_scale=5.0, linear=True,
                       n_init=1)
    np.testing.assert_array_equal(np.asarray(m.net.weights), np.asarray(ref.net.weights))
    np.testing.assert_array_equal(np.asarray(m.net.widths), np.asarray(ref.net.widths))
    assert m.net.linear is not None
    paper = fit_narx_rls(u, y, hidden=10, key=key, n_init=1)  # default: the paper's design
    ref = fit_narx_rls(u, y, hidden=10, key=key, mu=0.98, width_scale=1.0, linear=False,
                       n_init=1)
    np.testing.assert_array_equal(np.asarray(paper.net.weights), np.asarray(ref.net.weights))
    assert paper.net.linear is None
    # an explicit value beats the preset
    mixed = fit_narx_rls(u, y, hidden=10, key=key, preset="pipeline", linear=False, n_init=1)
    assert mixed.net.linear is None
    with pytest.raises(ValueError, match="`preset` must be one of"):
        fit_narx_rls(u, y, key=key, preset="fast")


def test_swapped_u_y_named():
    rng = np.random.default_rng(0)
    u, y = rng.uniform(size=(80, 2)), rng.uniform(size=(80, 4))
    with pytest.raises(ValueError, match="swapped"):
        fit_narx_rls(y, u, hidden=5, key=jax.random.key(0))
    m = fit_narx_rls(u, y, hidden=5, key=jax.random.key(0))  # the right way round
    assert (m.n_inputs, m.n_outputs) == (2, 4)
