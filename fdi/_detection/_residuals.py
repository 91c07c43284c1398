"""Residual generation: the paper's eqs. 15-17.

- eq. 15: e(k) = y(k) - ŷ(k), the modelling error of the independent (free-run) model;
- eq. 16: e_f(k) = μ e_f(k-1) + (1-μ) e(k), a first-order low-pass filter (unit DC gain);
- eq. 17: ε(k) = sqrt(e_f(k)ᵀ e_f(k)), optionally with per-channel weights.

Channels are the outputs in the order speed, pressure, temperature, afr; the functions are
generic over the number of channels. Time is the leading axis.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .._checks import as_float as _as_float
from .._checks import check_range as _check_range

# ---------------------------------------------------------------- eq. 15


def residual(y: ArrayLike, y_hat: ArrayLike) -> Float[Array, "n ..."]:
    """The modelling error e(k) = y(k) - ŷ(k) (paper eq. 15).

    **Arguments:**

    - `y`: measured outputs, shape `(N, n_out)` (or `(N,)`).
    - `y_hat`: the independent model's predictions, the same shape and units.

    **Returns:**

    `y - y_hat`, the same shape.

    **Raises:**

    `ValueError` if the shapes differ (a model trained on other outputs than the data has).
    """
    y = _as_float(y)
    y_hat = _as_float(y_hat)
    if y.shape != y_hat.shape:
        raise ValueError(
            f"y and y_hat must have the same shape (samples, outputs); got y {y.shape} and "
            f"y_hat {y_hat.shape}"
        )
    return y - y_hat


# ---------------------------------------------------------------- eq. 16


def low_pass_filter(
    e: ArrayLike, mu: ArrayLike, init: ArrayLike | None = None
) -> Float[Array, "n ..."]:
    """First-order low-pass filter e_f(k) = μ e_f(k-1) + (1-μ) e(k) (paper eq. 16).

    A `lax.scan` over the leading (time) axis. The DC gain is 1, so a constant residual
    passes unchanged once the filter has settled; the time constant is -dt / ln μ
    (μ = 0 passes `e` through unchanged).

    **Arguments:**

    - `e`: the raw residual, shape `(N, ...)`; time first.
    - `mu`: the filter constant, in [0, 1); a scalar or an array broadcastable to `e[0]`
      (one constant per channel). May be traced (vmap or grad over μ).
    - `init`: e_f(-1), the filter state before the first sample; broadcastable to `e[0]`.
      Default 0, so e_f(0) = (1-μ) e(0).

    **Returns:**

    e_f, the same shape as `e`.

    **Raises:**

    `ValueError` if μ is outside [0, 1) (checked at trace time when concrete, otherwise by
    `eqx.error_if` at run time).
    """
    e = _as_float(e)
    if e.ndim < 1:
        raise ValueError(f"e must have a leading time axis, got shape {e.shape}")
    mu = _check_range("mu", mu, 0.0, 1.0, low_closed=True, high_closed=False)
    dtype = jnp.result_type(e, mu)
    e = e.astype(dtype)
    mu = jnp.broadcast_to(jnp.asarray(mu, dtype), e.shape[1:])
    if init is None:
        state0 = jnp.zeros(e.shape[1:], dtype)
    else:
        state0 = jnp.broadcast_to(jnp.asarray(init, dtype), e.shape[1:])

    def step(prev, e_k):
        new = mu * prev + (1 - mu) * e_k
        return new, new

    _, e_f = jax.lax.scan(step, state0, e)
    return e_f


# ---------------------------------------------------------------- eq. 17


def residual_norm(e_f: ArrayLike, weights: ArrayLike | None = None) -> Float[Array, " n"]:
    """The residual norm ε(k) = sqrt(Σ_c (w_c e_f,c(k))²) (paper eq. 17 with w = 1).

    **Arguments:**

    - `e_f`: filtered residuals, shape `(N, n_out)`.
    - `weights`: optional per-channel weights w, shape `(n_out,)`, non-negative; e.g.
      `1 / scale` to make channels with different units or thresholds comparable. Default
      all ones (the paper's plain Euclidean norm).

    **Returns:**

    ε, shape `(N,)`.

    **Raises:**

    `ValueError` if `e_f` is not 2-D, `weights` has the wrong shape or a negative entry.
    """
    e_f = _as_float(e_f)
    if e_f.ndim != 2:
        raise ValueError(f"e_f must have shape (samples, channels), got {e_f.shape}")
    if weights is not None:
        weights = jnp.asarray(weights, e_f.dtype)
        if weights.shape != e_f.shape[1:]:
            raise ValueError(
                f"weights must have shape ({e_f.shape[1]},) (one per residual channel), "
                f"got {weights.shape}"
            )
        weights = _check_range("weights", weights, 0.0, np.inf, low_closed=True, high_closed=False)
        e_f = e_f * weights
    return jnp.sqrt(jnp.sum(e_f**2, axis=-1))


class Residuals(eqx.Module):
    """The residual time series of one scenario (paper eqs. 15-17).

    **Fields:**

    - `raw`: e(k) = y(k) - ŷ(k), shape `(N, n_out)`, in the outputs' units.
    - `filtered`: e_f(k) of eq. 16, shape `(N, n_out)`.
    - `norm`: ε(k) of eq. 17, shape `(N,)`.
    """

    raw: Float[Array, "n n_out"]
    filtered: Float[Array, "n n_out"]
    norm: Float[Array, " n"]


def compute_residuals(
    y: ArrayLike,
    y_hat: ArrayLike,
    *,
    mu: ArrayLike,
    init: ArrayLike | None = None,
    weights: ArrayLike | None = None,
) -> Residuals:
    """Eqs. 15-17 in one call: raw, filtered and norm residuals of one scenario.

    **Arguments:**

    - `y`, `y_hat`: measured outputs and model predictions, shape `(N, n_out)`.
    - `mu`: the eq. 16 filter constant in [0, 1) (scalar or per channel).
    - `init`: e_f(-1), default 0.
    - `weights`: optional per-channel weights for ε (see `residual_norm`).

    **Returns:**

    A `Residuals` pytree.
    """
    e = residual(y, y_hat)
    if e.ndim != 2:
        raise ValueError(f"y and y_hat must have shape (samples, outputs), got {e.shape}")
    e_f = low_pass_filter(e, mu, init)
    return Residuals(raw=e, filtered=e_f, norm=residual_norm(e_f, weights))
