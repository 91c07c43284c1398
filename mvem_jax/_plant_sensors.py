"""The sensors of a plant that is not the model: a slower EGO sensor, coloured noise,
drift (docs/engine.md, "Plant variants").

A `SensorChain` replaces the simulators' ideal (or `SensorOptions`) measurement when a
`Plant` has sensor departures. At each ECU sample k (time t_k = t0 + k·dt) the reading is
built in this order:

1. the `SensorOptions` lags, if any (`_sensors`);
2. the sensor fault's gain × (1 + f), as in `measure`;
3. **slower EGO sensor** on the AFR only: a transport delay of d seconds and a
   first-order lag τ ż = u(t − d) − z, integrated exactly for a reading linear between
   samples (the `SensorOptions` lags' assumption, `ego_filter_start`), at any d. The
   fault gain comes before this step: a faulty sensing element is read through the
   sensor's own dynamics;
4. **coloured noise**: × (1 + noise·e_k) with e_k a unit-variance AR(1) per output,
   e_0 = ε_0, e_k = φ·e_{k−1} + √(1 − φ²)·ε_k, where ε_k are the draws the i.i.d. model
   uses (`measure`: `normal(fold_in(key, k), (4,))`), so φ = 0 gives the model's noise;
   lag-1 autocorrelation φ, variance 1;
5. **drift**: × (1 + r·(t_k − t0) + w_k), a ramp of rate r [1/s] plus a random walk
   w_0 = 0, w_k = w_{k−1} + σ·√dt·η_k, η_k ~ N(0, 1) from `fold_in(fold_in(key,
   DRIFT_STREAM), k)` (Var w_k = σ²·k·dt); needs a key when σ > 0;
6. the `SensorOptions` quantisation, if any.

All quantities are per output in `OUTPUT_NAMES` order (speed, pressure, temperature, AFR),
relative (dimensionless factors on the reading).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._faults import sensor_factors
from ._sensors import SensorOptions, lag_coefficients, lag_init, lag_step, quantise

DRIFT_STREAM = 0x64726966  # the drift's draws: fold_in(fold_in(key, DRIFT_STREAM), k)


class SensorChain(eqx.Module):
    """A plant's measurement (module docstring), one scenario or a block's rows.

    **Fields:** `sensors` (`SensorOptions` or None); `ego_lag_s` [s], `ego_delay_s` [s]
    (scalars or (b,)); `noise_ar` [-], `drift_rate` [1/s], `drift_rw` [1/√s] ((4,) or
    (4, b)). Static: `dt` [s], `taps` (length of the delay line, ≥ 3), and which steps
    run (`ego`, `coloured`, `drift`, `walk`).
    """

    sensors: SensorOptions | None
    ego_lag_s: jax.Array
    ego_delay_s: jax.Array
    noise_ar: jax.Array
    drift_rate: jax.Array
    drift_rw: jax.Array
    dt: float = eqx.field(static=True)
    taps: int = eqx.field(static=True)
    ego: bool = eqx.field(static=True)
    coloured: bool = eqx.field(static=True)
    drift: bool = eqx.field(static=True)
    walk: bool = eqx.field(static=True)


def _segment(tau, h):
    """(a, b_prev, b_now) of the first-order lag τ ż = v − z over a stretch of length
    h [s] on which v is linear: z1 = a·z0 + b_prev·v0 + b_now·v1 (identity for h = 0,
    z1 = v1 for τ = 0)."""
    on = (tau > 0) & (h > 0)
    r = jnp.where(on, h / jnp.where(on, tau, 1.0), 1.0)
    a = jnp.where(on, jnp.exp(-r), jnp.where(h > 0, 0.0, 1.0))
    c = jnp.where(on, (1.0 - a) / r, jnp.where(h > 0, 0.0, 1.0))
    return a, c - a, 1.0 - c


def ego_filter_start(chain: SensorChain, afr0, dtype):
    """The EGO filter's constants and memory at rest at the first reading `afr0`.

    With the delay D = d/dt = m + f samples (0 ≤ f < 1), the delayed input v(t) =
    u(t − d) is linear between the instants t_k + f·dt, so each sample [t_{k−1}, t_k]
    is two linear stretches, of f·dt and (1 − f)·dt, each integrated exactly
    (`_segment`): exact for an input linear between samples at any delay. The memory
    is the lag's output and the delay line of the inputs u_k, u_{k−1}, ...; the
    constants are the two stretches' coefficients and one-hot picks of the line."""
    tau = jnp.asarray(chain.ego_lag_s, dtype)
    d = jnp.asarray(chain.ego_delay_s, dtype) * (1.0 / chain.dt)
    d = jnp.round(d * 1e6) * 1e-6  # 0.3/0.1 is 2.9999999999999996 samples: 3
    m = jnp.floor(d)
    f = d - m
    # the picks broadcast over the line's batch axis, also for a delay shared by the batch
    nd = max(jnp.ndim(d), jnp.ndim(afr0))
    j = jnp.arange(chain.taps, dtype=dtype).reshape((chain.taps,) + (1,) * nd)
    pick = lambda i: jnp.where(j == m + i, 1.0, 0.0)  # line[m + i]
    w_now = (1.0 - f) * pick(0) + f * pick(1)  # v(t_k)
    w_mid = pick(1)  # v at t_{k-1} + f·dt: u_{k-1-m}
    w_prev = (1.0 - f) * pick(1) + f * pick(2)  # v(t_{k-1})
    consts = (_segment(tau, f * chain.dt), _segment(tau, (1.0 - f) * chain.dt),
              (w_prev, w_mid, w_now))
    line = jnp.broadcast_to(afr0, (chain.taps,) + jnp.shape(afr0))
    return consts, (afr0, line)


def ego_filter_step(consts, memory, afr):
    """One sample of the EGO lag and delay: `(reading, memory)`."""
    (a1, p1, n1), (a2, p2, n2), (w_prev, w_mid, w_now) = consts
    z_prev, line = memory
    line = jnp.concatenate([afr[None], line[:-1]], axis=0)
    v_prev, v_mid, v_now = (jnp.sum(w * line, axis=0) for w in (w_prev, w_mid, w_now))
    z_mid = a1 * z_prev + p1 * v_prev + n1 * v_mid
    z = a2 * z_mid + p2 * v_mid + n2 * v_now
    return z, (z, line)


def ar1_step(phi, e_prev, eps, first):
    """e_k of the unit-variance AR(1) (module docstring); `first`: k == 0."""
    return jnp.where(first, eps, phi * e_prev + jnp.sqrt(1.0 - phi * phi) * eps)


def chain_start(chain: SensorChain, y_true0, dtype):
    """The chain's state at the first sample (`y_true0` (4,) or (4, b)): at rest."""
    lag = None
    if chain.sensors is not None:
        lag = (lag_coefficients(chain.sensors.lag_s, chain.dt, dtype), lag_init(y_true0))
    ego = ego_filter_start(chain, y_true0[3], dtype) if chain.ego else None
    zeros = jnp.zeros_like(y_true0)
    return lag, ego, zeros, zeros


def chain_read(chain: SensorChain, state, y_true, active, noise, eps, eta, k):
    """The reading at sample k: `(y_meas, state)`.

    `eps`: the noise draws ε_k ((4,) or (4, b)), or None (noise off); `eta`: the drift's
    draws η_k, or None (no random walk); `noise`: the relative noise level (scalar,
    (4,) or (4, 1))."""
    lag, ego, e_prev, w_prev = state
    y = y_true
    if lag is not None:
        coef, memory = lag
        y, memory = lag_step(coef, memory, y)
        lag = (coef, memory)
    y = y * sensor_factors(active)
    if ego is not None:
        consts, memory = ego
        afr, memory = ego_filter_step(consts, memory, y[3])
        y = jnp.concatenate([y[:3], afr[None]], axis=0)
        ego = (consts, memory)
    first = k == 0
    e = e_prev
    if eps is not None:
        e = ar1_step(chain.noise_ar, e_prev, eps, first) if chain.coloured else eps
        y = y * (1.0 + noise * e)
    w = w_prev
    if chain.drift:
        if eta is not None:
            step = chain.drift_rw * jnp.sqrt(jnp.asarray(chain.dt, y.dtype)) * eta
            w = jnp.where(first, jnp.zeros_like(w_prev), w_prev + step)
        t = jnp.asarray(k, y.dtype) * chain.dt
        y = y * (1.0 + (chain.drift_rate * t + w))
    if chain.sensors is not None:
        y = quantise(y, chain.sensors.resolution)
    return y, (lag, ego, e, w)


def noise_draws(key, k, dtype):
    """ε_k of one scenario: the draws `measure` makes (`normal(fold_in(key, k), (4,))`)."""
    return jax.random.normal(jax.random.fold_in(key, k), (4,), dtype=dtype)


def drift_draws(key, k, dtype):
    """η_k of one scenario's drift random walk."""
    return jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, DRIFT_STREAM), k),
                             (4,), dtype=dtype)
