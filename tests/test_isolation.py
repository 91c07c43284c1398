"""The isolation decision rule (filtered classifier outputs, the isolation threshold,
the alarm gate): by hand, under jit and vmap, and its input checks."""

import jax
import numpy as np
import pytest

import fdi

# ---------------------------------------------------------------- isolation decision rule


def test_isolate_hand():
    # Class 2's raw output is 1 from k = 0; mu = 0.5 -> filtered 0.5, 0.75, 0.875, 0.9375.
    # Threshold 0.6: k = 0 is below it -> no_fault; alarm off at k = 2 -> no_fault.
    n = 4
    out = np.zeros((n, 7))
    out[:, 2] = 1.0
    alarm = np.array([1, 1, 0, 1], bool)
    iso = fdi.isolate(out, alarm, mu=0.5, threshold=0.6)
    np.testing.assert_allclose(iso.filtered[:, 2], [0.5, 0.75, 0.875, 0.9375])
    np.testing.assert_array_equal(iso.decision, [0, 2, 0, 2])
    # Paper default threshold 0.1: k = 0 passes too.
    np.testing.assert_array_equal(fdi.isolate(out, alarm, mu=0.5).decision, [2, 2, 0, 2])
    # no_fault with the largest output -> no_fault even when alarmed.
    out2 = out.copy()
    out2[:, 0] = 2.0
    np.testing.assert_array_equal(fdi.isolate(out2, alarm, mu=0.5).decision, [0, 0, 0, 0])
    # The rule on pre-filtered outputs.
    np.testing.assert_array_equal(
        fdi.decision_from_filtered(iso.filtered, alarm, 0.6), iso.decision
    )


def test_isolate_jit_vmap():
    rng = np.random.default_rng(4)
    out = rng.random((3, 30, 7))
    alarm = rng.random((3, 30)) < 0.5
    f = lambda o, a: fdi.isolate(o, a, mu=0.7).decision
    ref = np.stack([f(o, a) for o, a in zip(out, alarm)])
    np.testing.assert_array_equal(jax.jit(jax.vmap(f))(out, alarm), ref)


@pytest.mark.parametrize("thr", [0.0, 1.0, -0.1, 1.5])
def test_isolate_bad_threshold(thr):
    with pytest.raises(ValueError, match=r"isolation threshold must be in \(0.0, 1.0\)"):
        fdi.isolate(np.zeros((3, 7)), np.ones(3, bool), mu=0.5, threshold=thr)


def test_isolate_bad_shapes():
    with pytest.raises(ValueError, match="alarm must have shape"):
        fdi.isolate(np.zeros((3, 7)), np.ones(4, bool), mu=0.5)
    with pytest.raises(ValueError, match="outputs must have shape"):
        fdi.isolate(np.zeros(3), np.ones(3, bool), mu=0.5)
