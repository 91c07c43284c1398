"""Saved detectors (`fdi.save_detector`, `fdi.load_detector`): the round trip bit for bit
with and without a classifier, and the named errors of a missing or damaged save."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
from fdi import DetectorFormatError, DetectorNotFoundError, load_detector, save_detector


def _synthetic_detector(classifier=True):
    rng = np.random.default_rng(5)
    spec = fdi.RegressorSpec.preset("paper_text")
    d = spec.n_regressors(2, 4)
    net = fdi.RBFNetwork(jnp.asarray(rng.uniform(size=(6, d))), jnp.asarray(0.731234567891),
                         jnp.asarray(rng.normal(size=(4, 6))), jnp.asarray(rng.normal(size=4)))
    model = fdi.NARXModel(net, fdi.MinMaxScaler(jnp.asarray([20.0, 1e-3]),
                                                jnp.asarray([60.0, 4e-3])),
                          fdi.MinMaxScaler(jnp.asarray([800.0, 0.3, 290.0, 13.0]),
                                           jnp.asarray([5000.0, 1.0, 310.0, 16.0])), spec)
    clf = None
    if classifier:
        cnet = fdi.RBFNetwork(jnp.asarray(rng.uniform(size=(5, 4))),
                              jnp.asarray(rng.uniform(0.5, 1.0, size=5)),
                              jnp.asarray(rng.normal(size=(7, 5))),
                              jnp.asarray(rng.normal(size=7)))
        clf = fdi.FaultClassifier(fdi.MinMaxScaler(jnp.asarray(-rng.uniform(size=4)),
                                                   jnp.asarray(rng.uniform(size=4))), cnet)
    th = fdi.Thresholds(lower=-rng.uniform(0.01, 0.1, 4), upper=rng.uniform(0.01, 0.1, 4))
    return fdi.Detector(model, th, clf, 0.9123456789, 0.1, n_consecutive=4, scaled=False)


def _assert_identical(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb and len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()


@pytest.mark.parametrize("classifier", [True, False])
def test_detector_round_trip_bit_for_bit(tmp_path, classifier):
    det = _synthetic_detector(classifier)
    meta = {"train": "reproduce", "seed": 3, "dt": 0.1}
    save_detector(tmp_path / "d", det, meta)
    back, meta2 = load_detector(tmp_path / "d")
    _assert_identical(det, back)
    assert meta2 == meta and back.n_consecutive == 4 and back.scaled is False
    assert (back.classifier is None) == (not classifier)
    assert not any(p.name.endswith(".tmp") for p in (tmp_path / "d").iterdir())
    assert eqx.tree_equal(det, back)  # same treedef (static fields) and equal leaves


def test_detector_load_errors(tmp_path):
    with pytest.raises(DetectorNotFoundError, match="does not exist"):
        load_detector(tmp_path / "none")
    d = save_detector(tmp_path / "d", _synthetic_detector(), {})
    side = json.loads((d / "detector.json").read_text())
    (d / "detector.json").write_text(json.dumps(dict(side, format_version=99)))
    with pytest.raises(DetectorFormatError, match="version 99"):
        load_detector(d)
    (d / "detector.json").write_text(json.dumps(side))
    leaves = (d / "detector.eqx").read_bytes()
    (d / "detector.eqx").write_bytes(leaves[:-8] + b"\0" * 8)
    with pytest.raises(DetectorFormatError, match="SHA-256"):
        load_detector(d)
    (d / "detector.eqx").unlink()
    with pytest.raises(DetectorNotFoundError, match="leaf file"):
        load_detector(d)
    with pytest.raises(ValueError, match="JSON-serialisable"):
        save_detector(tmp_path / "e", _synthetic_detector(), {"x": object()})
