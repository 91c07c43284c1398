"""Save/load: exact round trips, atomic writes, and clear errors."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fdi import (
    MinMaxScaler,
    NARXModel,
    RBFNetwork,
    RegressorSpec,
    load_model,
    predict_independent,
    save_model,
)


def _model(dtype=jnp.float64, seed=0):
    rng = np.random.default_rng(seed)
    spec = RegressorSpec.preset("paper_16")
    d = spec.n_regressors(2, 4)
    net = RBFNetwork(
        jnp.asarray(rng.uniform(size=(15, d)), dtype),
        jnp.asarray(0.7312345678901234, dtype),
        jnp.asarray(rng.normal(size=(4, 15)), dtype),
        jnp.asarray(rng.normal(size=4), dtype),
    )
    u_s = MinMaxScaler(jnp.asarray([20.0, 1e-3], dtype), jnp.asarray([60.0, 4e-3], dtype))
    y_s = MinMaxScaler(
        jnp.asarray([800.0, 0.3, 290.0, 13.0], dtype),
        jnp.asarray([5000.0, 1.0, 310.0, 16.0], dtype),
    )
    return NARXModel(net, u_s, y_s, spec)


def _assert_identical(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_round_trip_exact(tmp_path, dtype):
    model = _model(dtype)
    hyper = {"hidden": 15, "mu": 0.98, "p0": 1e8, "seed": 3, "spec": "paper_16"}
    path = save_model(tmp_path / "model.eqx", model, hyper)
    loaded, hyper2 = load_model(path)
    _assert_identical(model, loaded)
    assert loaded.spec == model.spec and hyper2 == hyper
    u = jnp.linspace(jnp.array([20.0, 1e-3]), jnp.array([60.0, 4e-3]), 50).astype(dtype)
    y0 = jnp.tile(jnp.array([1000.0, 0.5, 300.0, 14.7], dtype), (3, 1))
    np.testing.assert_array_equal(
        predict_independent(model, u, y0), predict_independent(loaded, u, y0)
    )
    meta = json.loads((tmp_path / "model.eqx.json").read_text())
    assert meta["format_version"] == 1 and meta["kind"] == "NARXModel"
    assert meta["structure"]["input_lags"] == [1, 2] and meta["structure"]["hidden"] == 15
    assert meta["scaling"]["y_hi"][0] == 5000.0
    # no temporary files left behind
    assert sorted(os.listdir(tmp_path)) == ["model.eqx", "model.eqx.json"]


def test_other_kinds_and_overwrite(tmp_path):
    net = RBFNetwork(np.ones((3, 2)), np.array([0.5, 1.0, 2.0]), np.ones((1, 3)), np.zeros(1))
    save_model(tmp_path / "net.eqx", net)
    loaded, hyper = load_model(tmp_path / "net.eqx")
    _assert_identical(net, loaded)
    assert hyper == {}
    scaler = MinMaxScaler(np.zeros(3), np.arange(1.0, 4.0))
    save_model(tmp_path / "s.eqx", scaler)
    _assert_identical(scaler, load_model(tmp_path / "s.eqx")[0])
    # overwrite in place
    save_model(tmp_path / "net.eqx", _model(), {"v": 2})
    loaded, hyper = load_model(tmp_path / "net.eqx")
    assert isinstance(loaded, NARXModel) and hyper == {"v": 2}


def test_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="leaf file"):
        load_model(tmp_path / "nothing.eqx")
    path = save_model(tmp_path / "m.eqx", _model())
    side = tmp_path / "m.eqx.json"

    meta = json.loads(side.read_text())
    meta["format_version"] = 99
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="format version 99"):
        load_model(path)

    meta["format_version"] = 1
    meta["format"] = "something-else"
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a mvem-fdi-model side-car"):
        load_model(path)

    save_model(path, _model())
    with open(path, "r+b") as f:  # corrupt one byte of the leaves
        f.seek(-1, os.SEEK_END)
        last = f.read(1)
        f.seek(-1, os.SEEK_END)
        f.write(bytes([last[0] ^ 1]))
    with pytest.raises(ValueError, match="does not match its side-car"):
        load_model(path)

    os.remove(side)
    with pytest.raises(FileNotFoundError, match="side-car"):
        load_model(path)
    with pytest.raises(ValueError, match="`hyper` must be JSON"):
        save_model(tmp_path / "x.eqx", _model(), {"key": object()})
    with pytest.raises(ValueError, match="`model` must be"):
        save_model(tmp_path / "x.eqx", {"a": jnp.ones(2)})
    with pytest.raises(FileNotFoundError, match="does not exist"):
        save_model(tmp_path / "no_dir" / "x.eqx", _model())


def test_float64_model_without_x64(tmp_path):
    path = save_model(tmp_path / "m.eqx", _model(jnp.float64))
    with jax.enable_x64(False):
        with pytest.raises(ValueError, match="enable float64"):
            load_model(path)
