"""A synthetic 2-input, 2-output nonlinear dynamic system shared by the NARX tests
(simulated in NumPy, independent of the library)."""

import jax.numpy as jnp
import numpy as np


def _ras(n, rng, hold=(10, 40), channels=2):
    """Random-amplitude steps in [0, 1], each held 10-40 samples (like the paper's RAS)."""
    out = np.empty((n, channels))
    for c in range(channels):
        k = 0
        while k < n:
            h = int(rng.integers(*hold))
            out[k : k + h, c] = rng.uniform(0.0, 1.0)
            k += h
    return out


def simulate(u):
    """y1 second order, y2 first order, coupled, saturating and bilinear terms; outputs
    stay positive (like engine speed or pressure)."""
    n = u.shape[0]
    y = np.empty((n, 2))
    y[:2] = [1.0, 1.0]
    for k in range(2, n):
        y1, y2 = y[k - 1]
        y[k, 0] = (
            1.2 * y1
            - 0.4 * y[k - 2, 0]
            + 0.2 * np.tanh(3 * (u[k - 1, 0] - 0.5))
            + 0.1 * u[k - 1, 1] * y2
            + 0.2
        )
        y[k, 1] = 0.8 * y2 + 0.1 * y1**2 / (1 + y1) + 0.15 * u[k - 1, 1] + 0.05
    return y


def dataset(n, seed):
    u = _ras(n, np.random.default_rng(seed))
    return u, simulate(u)


def scaled_mae(model, y, y_hat):
    """Per-output MAE in the model's scaled units (eq. 14), skipping the first max_lag rows."""
    s = model.y_scaler
    return np.asarray(
        jnp.mean(jnp.abs(s.transform(y) - s.transform(y_hat))[model.max_lag :], axis=0)
    )
