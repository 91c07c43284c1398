"""Gradient training through the free run: gradients against finite differences, quick
training runs that must reach a stated held-out MAE, frozen parameters, bounded memory."""

import equinox as eqx
import jax
import numpy as np
import optax
import pytest
from synthetic_system import _ras, dataset, scaled_mae, simulate  # noqa: F401

from fdi import fit_narx_rls, init_narx, predict_independent, simulation_loss, train_narx_grad
from fdi._models._train_grad import _loss, _setup

# ---------------------------------------------------------------------------------------
# the same synthetic 2-input 2-output system as test_narx.py
# ---------------------------------------------------------------------------------------


def free_run_mae(model, u, y):
    return scaled_mae(model, y, predict_independent(model, u, y))


@pytest.fixture(scope="module")
def data():
    return dataset(2070, 0), dataset(800, 1)


@pytest.fixture(scope="module")
def rls_model(data):
    (u, y), _ = data
    return fit_narx_rls(u, y, hidden=15, mu=1.0, key=jax.random.key(0))


# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("loss", ["full", "truncated"])
def test_gradient_vs_finite_differences(loss):
    u, y = dataset(150, 3)
    # random centres (no K-means compile), per-unit widths so that every width gets its
    # own derivative, random weights
    model = init_narx(
        u,
        y,
        hidden=4,
        centres="random",
        shared_width=False,
        weight_scale=0.3,
        key=jax.random.key(0),
    )
    kw = dict(loss=loss, window=30, stride=20)
    f = eqx.filter_jit(lambda m: simulation_loss(m, u, y, **kw))
    grad = eqx.filter_jit(eqx.filter_grad(f))(model)
    rng = np.random.default_rng(0)
    eps = 1e-6
    for where in (
        lambda m: m.net.weights,
        lambda m: m.net.bias,
        lambda m: m.net.centres,
        lambda m: m.net.widths,
    ):
        leaf = where(model)
        for _ in range(2):
            v = rng.normal(size=leaf.shape)
            plus = f(eqx.tree_at(where, model, leaf + eps * v))
            minus = f(eqx.tree_at(where, model, leaf - eps * v))
            fd = (plus - minus) / (2 * eps)
            ad = np.sum(np.asarray(where(grad)) * v)
            np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-12)
    # checkpointing changes memory, not the gradient
    g_nock = eqx.filter_jit(
        eqx.filter_grad(lambda m: simulation_loss(m, u, y, checkpoint=False, **kw))
    )(model)
    np.testing.assert_allclose(g_nock.net.weights, grad.net.weights, rtol=1e-12)


def test_truncated_training_beats_rls(rls_model, data):
    (u, y), (uv, yv) = data
    before = free_run_mae(rls_model, uv, yv)
    trained, hist = train_narx_grad(
        rls_model, u, y, optimizer=optax.adam(1e-2), steps=150, loss="truncated", window=50
    )
    after = free_run_mae(trained, uv, yv)
    print(f"held-out free-run MAE: RLS {before} -> truncated-window training {after}")
    assert hist.shape == (150,) and hist[-1] < 0.2 * hist[0]
    assert np.all(after < 0.5 * before) and np.all(after < 0.035)


def test_full_and_multiple_shooting(rls_model, data):
    (u, y), (uv, yv) = data
    before = free_run_mae(rls_model, uv, yv)
    for loss, kw in (("full", {}), ("multiple_shooting", dict(window=50))):
        trained, hist = train_narx_grad(
            rls_model, u, y, optimizer=optax.adam(1e-2), steps=80, loss=loss, **kw
        )
        after = free_run_mae(trained, uv, yv)
        print(f"{loss}: held-out free-run MAE {before} -> {after}")
        assert hist[-1] < 0.2 * hist[0]
        assert np.all(after < 0.75 * before)


def test_from_scratch_with_frozen_centres(data):
    (u, y), (uv, yv) = data
    start = init_narx(u, y, hidden=15, width_scale=4.0, key=jax.random.key(0))
    trained, hist = train_narx_grad(
        start,
        u,
        y,
        optimizer=optax.adam(3e-2),
        steps=150,
        loss="truncated",
        window=50,
        train_centres=False,
        train_widths=False,
    )
    np.testing.assert_array_equal(trained.net.centres, start.net.centres)
    np.testing.assert_array_equal(trained.net.widths, start.net.widths)
    np.testing.assert_array_equal(trained.y_scaler.lo, start.y_scaler.lo)
    assert not np.array_equal(trained.net.weights, start.net.weights)
    after = free_run_mae(trained, uv, yv)
    print(f"from scratch, frozen centres/widths: held-out free-run MAE {after}")
    assert np.all(after < 0.06)


def test_memory_bounded_on_2070_steps(data):
    (u, y), _ = data
    model = init_narx(u, y, hidden=30, centres="random", key=jax.random.key(0))
    temp = {}
    for ck in (False, True):
        u_s, y_s, cfg = _setup(model, u, y, "full", 100, None, 0.0, ck)
        g = jax.jit(jax.grad(lambda m: _loss((m, None), u_s, y_s, cfg)))
        stats = g.lower(model).compile().memory_analysis()
        if stats is None:
            pytest.skip("no memory analysis on this backend")
        temp[ck] = stats.temp_size_in_bytes
    print(
        f"gradient of a 2070-step free run, 30 units: temporary memory "
        f"{temp[False] / 1e6:.1f} MB without checkpointing, {temp[True] / 1e6:.2f} MB with"
    )
    assert temp[True] < 0.1 * temp[False]
    # with checkpointing: O(N) small carries, not O(N H d)
    assert temp[True] < 2070 * 16 * 8 * 4


def test_bad_inputs(rls_model, data):
    (u, y), _ = data
    with pytest.raises(ValueError, match="`loss`"):
        train_narx_grad(rls_model, u, y, loss="shooting", steps=1)
    with pytest.raises(ValueError, match="`window`"):
        train_narx_grad(rls_model, u, y, loss="truncated", window=0, steps=1)
    with pytest.raises(ValueError, match="`window`"):
        train_narx_grad(rls_model, u, y, loss="multiple_shooting", window=1, steps=1)
    with pytest.raises(ValueError, match="`window`"):
        train_narx_grad(rls_model, u, y, loss="truncated", window=5000, steps=1)
    with pytest.raises(ValueError, match="`stride`"):
        train_narx_grad(rls_model, u, y, loss="truncated", stride=0, steps=1)
    with pytest.raises(ValueError, match="`steps`"):
        train_narx_grad(rls_model, u, y, steps=-1)
    with pytest.raises(ValueError, match="continuity_weight"):
        train_narx_grad(rls_model, u, y, loss="multiple_shooting", continuity_weight=-1.0)
    with pytest.raises(ValueError, match="columns"):
        train_narx_grad(rls_model, u[:, :1], y, steps=1)
    y_nan = y.copy()
    y_nan[7, 0] = np.nan
    with pytest.raises(ValueError, match="`y` must be finite"):
        train_narx_grad(rls_model, u, y_nan, steps=1)


# ---------------------------------------------------------------------------------------
# per-output loss weights and the trainable distance metric
# ---------------------------------------------------------------------------------------


def test_output_weights(rls_model, data):
    (u, y), _ = data
    plain = simulation_loss(rls_model, u, y, loss="truncated", window=50)
    ones = simulation_loss(rls_model, u, y, loss="truncated", window=50, output_weights=[1, 1])
    np.testing.assert_allclose(ones, plain, rtol=1e-14)
    # the loss is the mean over outputs of w_j² × that output's mean squared error
    per = [
        simulation_loss(rls_model, u, y, loss="truncated", window=50, output_weights=w)
        for w in ([1.0, 1e-6], [1e-6, 1.0])
    ]
    two = simulation_loss(rls_model, u, y, loss="truncated", window=50, output_weights=[1, 2])
    np.testing.assert_allclose(two, per[0] + 4 * per[1], rtol=1e-9)
    for bad in ([1.0], [1.0, 0.0], [1.0, np.nan]):
        with pytest.raises(ValueError, match="output_weights"):
            simulation_loss(rls_model, u, y, output_weights=bad)
    with pytest.raises(ValueError, match="output_weights"):
        train_narx_grad(rls_model, u, y, steps=1, output_weights=[1, 2, 3])


def test_metric_trains_and_round_trips(rls_model, data, tmp_path):
    from fdi import load_model, save_model
    from fdi._models._rbf import with_metric

    (u, y), (uv, yv) = data
    start = eqx.tree_at(lambda m: m.net, rls_model, with_metric(rls_model.net, "full"))
    np.testing.assert_allclose(predict_independent(start, uv, yv),
                               predict_independent(rls_model, uv, yv), rtol=1e-12)
    trained, hist = train_narx_grad(start, u, y, optimizer=optax.adam(1e-2), steps=60,
                                    window=50, output_weights=[1.0, 2.0])
    assert not np.array_equal(trained.net.metric, start.net.metric)
    assert hist[-1] < hist[0]
    save_model(tmp_path / "m.eqx", trained)
    back, _ = load_model(tmp_path / "m.eqx")
    for a, b in zip(jax.tree_util.tree_leaves(trained), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(predict_independent(back, uv, yv),
                                  predict_independent(trained, uv, yv))
    # a model without a metric keeps its side-car as before (no "metric_shape" key)
    save_model(tmp_path / "plain.eqx", rls_model)
    side = (tmp_path / "plain.eqx.json").read_text()
    assert "metric_shape" not in side
    assert load_model(tmp_path / "plain.eqx")[0].net.metric is None
