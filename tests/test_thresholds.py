"""Detection bands, thresholds from fault-free data, the N-consecutive rule, band scores."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi


def test_thresholds_construction_and_validation():
    t = fdi.Thresholds(lower=[-1.0, -2.0], upper=[1.0, 0.5])
    assert t.n_out == 2
    s = fdi.Thresholds.symmetric([0.1, 0.2])
    np.testing.assert_array_equal(s.lower, [-0.1, -0.2])
    np.testing.assert_array_equal(s.upper, [0.1, 0.2])
    with pytest.raises(ValueError, match="lower < upper"):
        fdi.Thresholds(lower=[-1.0, 1.0], upper=[1.0, 1.0])
    with pytest.raises(ValueError, match="same shape"):
        fdi.Thresholds(lower=[-1.0, -1.0], upper=[1.0])
    with pytest.raises(ValueError, match="1-D"):
        fdi.Thresholds(lower=-1.0, upper=1.0)


def test_paper_thresholds():
    t = fdi.paper_thresholds()
    # speed, pressure, temperature, afr (paper section 6).
    np.testing.assert_allclose(t.lower, [-0.008, -0.018, -0.01, -0.06])
    np.testing.assert_allclose(t.upper, [0.008, 0.065, 0.01, 0.18])


def test_thresholds_from_fault_free_hand_values():
    # Channel 0: 1001 evenly spaced values on [-1, 2]; the linear-interpolation quantiles
    # are q_hi = -1 + 3*0.9 = 1.7 and q_lo = -1 + 3*0.1 = -0.7; margin 0.1 gives
    # upper = 1.7 + 0.17 = 1.87 and lower = -0.7 - 0.07 = -0.77.
    # Channel 1: values on [1, 3] (a biased residual): q_lo = 1.2 -> lower = 1.2 - 0.12 = 1.08,
    # q_hi = 2.8 -> upper = 3.08 (the margin widens on both sides).
    r = np.stack([np.linspace(-1, 2, 1001), np.linspace(1, 3, 1001)], axis=1)
    t = fdi.thresholds_from_fault_free(r, quantile=0.9, margin=0.1)
    np.testing.assert_allclose(t.lower, [-0.77, 1.08], rtol=1e-12)
    np.testing.assert_allclose(t.upper, [1.87, 3.08], rtol=1e-12)
    # Defaults: quantile 0.999, margin 0.1, against NumPy's quantile.
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 700, 4))  # pooled over the leading axis
    t = fdi.thresholds_from_fault_free(x)
    flat = x.reshape(-1, 4)
    q_hi, q_lo = np.quantile(flat, 0.999, axis=0), np.quantile(flat, 0.001, axis=0)
    np.testing.assert_allclose(t.upper, q_hi + 0.1 * np.abs(q_hi), rtol=1e-12)
    np.testing.assert_allclose(t.lower, q_lo - 0.1 * np.abs(q_lo), rtol=1e-12)
    # Under jit.
    tj = jax.jit(fdi.thresholds_from_fault_free)(x)
    np.testing.assert_allclose(tj.upper, t.upper, rtol=1e-12)


def test_thresholds_from_fault_free_mask():
    r = np.stack([np.linspace(-1, 2, 1001), np.linspace(1, 3, 1001)], axis=1)
    spoiled = np.concatenate([r, np.full((50, 2), 100.0)])  # e.g. faulty samples
    mask = np.r_[np.ones(1001, bool), np.zeros(50, bool)]
    t = fdi.thresholds_from_fault_free(spoiled, quantile=0.9, margin=0.1, mask=mask)
    np.testing.assert_allclose(t.upper, [1.87, 3.08], rtol=1e-12)
    with pytest.raises(ValueError, match="mask must have shape"):
        fdi.thresholds_from_fault_free(spoiled, mask=mask[:-1])


def test_thresholds_from_fault_free_bad_inputs():
    r = np.random.default_rng(0).normal(size=(100, 2))
    with pytest.raises(ValueError, match="quantile must be in"):
        fdi.thresholds_from_fault_free(r, quantile=0.4)
    with pytest.raises(ValueError, match="quantile must be in"):
        fdi.thresholds_from_fault_free(r, quantile=1.01)
    with pytest.raises(ValueError, match="margin must be in"):
        fdi.thresholds_from_fault_free(r, margin=-0.1)
    with pytest.raises(ValueError, match="lower < upper"):
        fdi.thresholds_from_fault_free(np.zeros((100, 2)))  # no spread
    with pytest.raises(ValueError, match="samples, channels"):
        fdi.thresholds_from_fault_free(np.zeros(100))


# Channel 0 band [-1, 1], channel 1 band [0, 2].
BANDS = fdi.Thresholds(lower=[-1.0, 0.0], upper=[1.0, 2.0])
# Hand-made filtered residuals: channel 0 is outside at k = 1, 3, 4, 5 (1.0 itself is inside),
# channel 1 outside at k = 6, 7 (-0.5 and 2.5).
E_F = np.array(
    [
        [0.0, 1.0],
        [1.5, 1.0],
        [1.0, 1.0],
        [-2.0, 1.0],
        [1.2, 1.0],
        [3.0, 1.0],
        [0.0, -0.5],
        [0.0, 2.5],
        [0.0, 1.0],
    ]
)


def test_detect_plain():
    d = fdi.detect(E_F, BANDS)
    outside0 = [0, 1, 0, 1, 1, 1, 0, 0, 0]
    outside1 = [0, 0, 0, 0, 0, 0, 1, 1, 0]
    np.testing.assert_array_equal(d.outside[:, 0], outside0)
    np.testing.assert_array_equal(d.outside[:, 1], outside1)
    np.testing.assert_array_equal(d.flags, d.outside)
    np.testing.assert_array_equal(d.alarm, [0, 1, 0, 1, 1, 1, 1, 1, 0])


def test_detect_consecutive():
    # N = 2: channel 0's runs are {1} (too short) and {3,4,5} -> flagged at 4, 5;
    # channel 1's run {6,7} is flagged at 7 only (the rule counts per channel, so 5 and 6,
    # outside on different channels, do not combine).
    d = fdi.detect(E_F, BANDS, n_consecutive=2)
    np.testing.assert_array_equal(d.flags[:, 0], [0, 0, 0, 0, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(d.flags[:, 1], [0, 0, 0, 0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(d.alarm, [0, 0, 0, 0, 1, 1, 0, 1, 0])
    # N = 3: only k = 5.
    d3 = fdi.detect(E_F, BANDS, n_consecutive=3)
    np.testing.assert_array_equal(d3.alarm, [0, 0, 0, 0, 0, 1, 0, 0, 0])


def test_detect_jit_vmap():
    e2 = np.stack([E_F, -E_F])
    ref = [fdi.detect(x, BANDS, 2).alarm for x in e2]
    out = jax.jit(jax.vmap(fdi.detect, in_axes=(0, None, None)), static_argnums=2)(e2, BANDS, 2)
    np.testing.assert_array_equal(out.alarm, np.stack(ref))
    # vmap over a batch of thresholds (scaled bands).
    scales = jnp.array([1.0, 10.0])
    batch = jax.vmap(lambda s: fdi.Thresholds(lower=BANDS.lower * s, upper=BANDS.upper * s))(scales)
    out = jax.vmap(fdi.detect, in_axes=(None, 0))(E_F, batch)
    np.testing.assert_array_equal(out.alarm[0], fdi.detect(E_F, BANDS).alarm)
    # Bands x10: [-10, 10] and [0, 20]; only channel 1's -0.5 (k = 6) stays outside.
    np.testing.assert_array_equal(out.alarm[1], [0, 0, 0, 0, 0, 0, 1, 0, 0])


def test_detect_one_channel_norm():
    eps = np.array([0.1, 0.6, 0.4])
    d = fdi.detect(eps, fdi.Thresholds(lower=[-np.inf], upper=[0.5]))
    np.testing.assert_array_equal(d.alarm, [0, 1, 0])
    assert d.flags.shape == (3, 1)


def test_detect_bad_inputs():
    with pytest.raises(ValueError, match="thresholds have 2 channels"):
        fdi.detect(np.zeros((5, 4)), BANDS)
    with pytest.raises(ValueError, match="n_consecutive"):
        fdi.detect(E_F, BANDS, n_consecutive=0)
    with pytest.raises(ValueError, match="n_consecutive"):
        fdi.detect(E_F, BANDS, n_consecutive=1.5)
    with pytest.raises(ValueError, match="must be a Thresholds"):
        fdi.detect(E_F, (BANDS.lower, BANDS.upper))


def test_band_exceedance():
    s = fdi.band_exceedance(E_F, BANDS)
    # Channel 0: centre 0, half-width 1 -> |e|; channel 1: centre 1, half-width 1 -> |e - 1|.
    expect = np.max(np.abs(E_F - np.array([0.0, 1.0])), axis=1)
    np.testing.assert_allclose(s, expect)
    np.testing.assert_array_equal(s > 1, fdi.detect(E_F, BANDS).alarm)
