"""The two-sided CUSUM detector against a hand computation, both reset semantics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi

# r = [0, 2, 2, 2, -3, 0], drift nu = 0.5, threshold h = 2.
R = np.array([0.0, 2.0, 2.0, 2.0, -3.0, 0.0])


def test_cusum_reset_zero_hand():
    # g+(k) = max(0, g+(k-1) + r - 0.5):
    #   k0: max(0, -0.5) = 0; k1: 1.5; k2: 3.0 > 2 -> alarm, restart from 0;
    #   k3: 0 + 1.5 = 1.5; k4: max(0, 1.5 - 3.5) = 0; k5: 0.
    # g-(k) = max(0, g-(k-1) - r - 0.5):
    #   k0..k3: 0; k4: 0 + 3 - 0.5 = 2.5 > 2 -> alarm, restart; k5: max(0, -0.5) = 0.
    c = fdi.cusum(R, drift=0.5, threshold=2.0)
    np.testing.assert_allclose(c.g_pos[:, 0], [0, 1.5, 3.0, 1.5, 0, 0])
    np.testing.assert_allclose(c.g_neg[:, 0], [0, 0, 0, 0, 2.5, 0])
    np.testing.assert_array_equal(c.alarm, [0, 0, 1, 0, 1, 0])


def test_cusum_no_reset_hand():
    # g+: as above to k2 = 3.0 (alarm), then k3: 3.0 + 1.5 = 4.5 (alarm),
    #     k4: max(0, 4.5 - 3.5) = 1.0, k5: max(0, 1.0 - 0.5) = 0.5.
    # g-: k4: 2.5 (alarm), k5: max(0, 2.5 - 0 - 0.5) = 2.0, not > 2 (strict) -> no alarm.
    c = fdi.cusum(R, drift=0.5, threshold=2.0, reset="none")
    np.testing.assert_allclose(c.g_pos[:, 0], [0, 1.5, 3.0, 4.5, 1.0, 0.5])
    np.testing.assert_allclose(c.g_neg[:, 0], [0, 0, 0, 0, 2.5, 2.0])
    np.testing.assert_array_equal(c.alarm, [0, 0, 1, 1, 1, 0])


def test_cusum_per_channel_parameters():
    # Channel 0 as above; channel 1 gets -R with nu = 0 and h = 5:
    # g+ of -R: k4: 3 -> 3, k5: 3 ; g- of -R = cumulative sum of R clipped at 0:
    #   0, 2, 4, 6 > 5 -> alarm and restart, k4: max(0, 0 - 3) = 0, k5: 0.
    r = np.stack([R, -R], axis=1)
    c = fdi.cusum(r, drift=[0.5, 0.0], threshold=[2.0, 5.0])
    np.testing.assert_allclose(c.g_pos[:, 1], [0, 0, 0, 0, 3, 3])
    np.testing.assert_allclose(c.g_neg[:, 1], [0, 2, 4, 6, 0, 0])
    np.testing.assert_array_equal(c.flags[:, 1], [0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(c.alarm, [0, 0, 1, 1, 1, 0])


def test_cusum_jit_vmap():
    r = np.stack([np.stack([R, -R], 1), np.stack([-R, R], 1)])  # two scenarios
    f = lambda x: fdi.cusum(x, drift=0.5, threshold=2.0)
    out = jax.jit(jax.vmap(f))(r)
    for i in range(2):
        ref = f(r[i])
        np.testing.assert_allclose(out.g_pos[i], ref.g_pos)
        np.testing.assert_array_equal(out.alarm[i], ref.alarm)
    # vmap over thresholds.
    hs = jnp.array([2.0, 10.0])
    over_h = jax.vmap(lambda h: fdi.cusum(R, drift=0.5, threshold=h).alarm)(hs)
    np.testing.assert_array_equal(over_h[0], [0, 0, 1, 0, 1, 0])
    assert not np.any(over_h[1])


def test_cusum_bad_inputs():
    with pytest.raises(ValueError, match="reset must be one of"):
        fdi.cusum(R, drift=0.5, threshold=2.0, reset="hold")
    with pytest.raises(ValueError, match="drift must be in"):
        fdi.cusum(R, drift=-0.1, threshold=2.0)
    with pytest.raises(ValueError, match="threshold must be in"):
        fdi.cusum(R, drift=0.1, threshold=0.0)
    with pytest.raises(ValueError, match="threshold must be a scalar or have shape"):
        fdi.cusum(np.zeros((6, 2)), drift=0.1, threshold=[1.0, 2.0, 3.0])
