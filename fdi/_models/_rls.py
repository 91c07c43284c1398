"""Recursive least squares with a forgetting factor, as an `init`/`update` pair run by
`lax.scan` (the paper's weight training, after Zhai et al. 2007).

Model: y(k) ≈ wᵀ φ(k), w of shape (n_features, n_outputs); the covariance P is shared by
all outputs because they share the regressor φ. With forgetting factor μ the recursion
minimises Σ_k μ^(N−k) ‖y(k) − wᵀφ(k)‖² + μ^N (w − w0)ᵀ P0⁻¹ (w − w0); with μ = 1 and a
large P0 this is ordinary least squares (what the tests check against `lstsq`).

Two covariance updates, picked by the state type:

- [`RLSState`][] (w, P): the exactly symmetric form g = Pφ, P ← (P − g gᵀ/(μ + φᵀg))/μ.
  Matches batch least squares to ~1e-9 in float64. In float32 with P(0) = 1e8·I it is
  unreliable: the first update subtracts two numbers of order 1e8 to leave one of order 1,
  so P loses definiteness (garbage fits; `tests/test_rls.py` shows it), and with μ < 1
  and many units it fails at any P(0).
- [`SqrtRLSState`][] (w, S) with P = S Sᵀ: Potter's square-root update, same cost class
  (O(n²) per sample). S spans only the square root of P's dynamic range (1e4 instead of
  1e8), and P = S Sᵀ is positive semi-definite by construction, so float32 stays close to
  float64 (`tests/test_rls.py`). This is the default for every dtype but float64, and
  [`rls_init`][] refuses the symmetric form outside float64 rather than let it diverge
  silently.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._scaling import _as_2d, _check_finite, _is_concrete


class RLSState(eqx.Module):
    """RLS state with the covariance P itself (symmetric update)."""

    w: Float[Array, "n m"]
    """Weights: prediction is wᵀφ."""
    P: Float[Array, "n n"]
    """Covariance (inverse information) matrix."""
    mu: Float[Array, ""]
    """Default forgetting factor, in (0, 1]."""


class SqrtRLSState(eqx.Module):
    """RLS state with a square root S of the covariance, P = S Sᵀ (Potter's update)."""

    w: Float[Array, "n m"]
    """Weights: prediction is wᵀφ."""
    S: Float[Array, "n n"]
    """Square root of the covariance."""
    mu: Float[Array, ""]
    """Default forgetting factor, in (0, 1]."""

    @property
    def P(self) -> Float[Array, "n n"]:
        return self.S @ self.S.T


def _check_mu(mu) -> None:
    if _is_concrete(mu):
        m = np.asarray(mu)
        if m.shape != () or not (0.0 < float(m) <= 1.0):
            raise ValueError(f"`mu` (forgetting factor) must be a scalar in (0, 1]; got {mu!r}.")


def rls_init(
    n_features: int,
    n_outputs: int,
    p0: float = 1e8,
    w0: float | ArrayLike = 1e-6,
    mu: float = 0.98,
    dtype=None,
    *,
    sqrt: bool | None = None,
) -> RLSState | SqrtRLSState:
    """Initial RLS state: w(0) = w0·U (U all ones, as the paper's text defines it) and
    P(0) = p0·I.

    **Arguments:**

    - `n_features`: length n of the regressor φ (e.g. H hidden units + 1 for the bias).
    - `n_outputs`: m.
    - `p0`: initial covariance scale, > 0 (paper: 1e8 for the model, 1e5 for the
      classifier).
    - `w0`: a scalar (times the all-ones matrix, the paper's "1e-6 × U"; its effect is
      negligible next to a large p0), or an (n, m) array, e.g. small uniform random
      values if that reading of U is wanted.
    - `mu`: forgetting factor in (0, 1] stored as the default for [`rls_update`][].
    - `dtype`: floating dtype of the state (default: JAX's default float).
    - `sqrt`: use Potter's square-root form. Default (None): square root unless `dtype`
      is float64. `sqrt=False` with any other dtype is a ValueError (it diverges).

    **Returns:** an [`RLSState`][] or [`SqrtRLSState`][].
    """
    if not isinstance(n_features, (int, np.integer)) or n_features < 1:
        raise ValueError(f"`n_features` must be an integer >= 1; got {n_features!r}.")
    if not isinstance(n_outputs, (int, np.integer)) or n_outputs < 1:
        raise ValueError(f"`n_outputs` must be an integer >= 1; got {n_outputs!r}.")
    if _is_concrete(p0) and not (np.ndim(p0) == 0 and np.isfinite(p0) and float(p0) > 0):
        raise ValueError(f"`p0` (initial covariance scale) must be finite and > 0; got {p0!r}.")
    _check_mu(mu)
    dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
    if sqrt is None:
        sqrt = dtype != jnp.float64
    elif not sqrt and dtype != jnp.float64:
        raise ValueError(
            f"`sqrt=False` (the symmetric covariance update) needs float64; with dtype "
            f"{dtype} it loses positive definiteness and fits garbage (with P(0) = 1e8·I, "
            f"and with many units and mu < 1 at any P(0)). Use "
            f"`sqrt=True` (the default outside float64) or enable float64 with "
            f'jax.config.update("jax_enable_x64", True).'
        )
    w = jnp.broadcast_to(jnp.asarray(w0, dtype), (n_features, n_outputs))
    eye = jnp.eye(n_features, dtype=dtype)
    mu = jnp.asarray(mu, dtype)
    p0 = jnp.asarray(p0, dtype)
    if not (_is_concrete(mu) and _is_concrete(p0)):
        mu = eqx.error_if(mu, (mu <= 0) | (mu > 1), "`mu` must be in (0, 1].")
        p0 = eqx.error_if(p0, ~(p0 > 0), "`p0` must be > 0.")
    if sqrt:
        return SqrtRLSState(w, jnp.sqrt(p0) * eye, mu)
    return RLSState(w, p0 * eye, mu)


def rls_update(
    state: RLSState | SqrtRLSState,
    phi: Float[ArrayLike, " n"],
    y: Float[ArrayLike, " m"],
    mu: float | None = None,
) -> RLSState | SqrtRLSState:
    """One RLS step with regressor `phi` and target `y`.

    **Arguments:**

    - `state`: from [`rls_init`][] or a previous update.
    - `phi`: regressor, shape (n,).
    - `y`: target, shape (m,).
    - `mu`: forgetting factor in (0, 1]; default: the one in `state`.

    **Returns:** the new state (same type). Pure; use it inside `lax.scan`.
    """
    if mu is None:
        mu = state.mu
    else:
        _check_mu(mu)
    phi = jnp.asarray(phi, state.w.dtype)
    y = jnp.asarray(y, state.w.dtype)
    mu = jnp.asarray(mu, state.w.dtype)
    e = y - state.w.T @ phi  # a-priori error
    if isinstance(state, SqrtRLSState):
        # Potter: f = Sᵀφ, α = μ + fᵀf, gain k = S f / α,
        # S ← (S − γ (S f) fᵀ)/√μ with γ = 1/(α + √(μα)), so that S Sᵀ equals the
        # symmetric update's P exactly in exact arithmetic.
        S = state.S
        f = S.T @ phi
        alpha = mu + f @ f
        Sf = S @ f
        gamma = 1.0 / (alpha + jnp.sqrt(mu * alpha))
        w = state.w + jnp.outer(Sf / alpha, e)
        # scalar factors first, then one multiply per entry: cheaper on a CPU than
        # dividing the (n, n) matrix by a traced scalar every step
        S = S * (1.0 / jnp.sqrt(mu)) - jnp.outer(Sf * (gamma / jnp.sqrt(mu)), f)
        return SqrtRLSState(w, S, state.mu)
    P = state.P
    g = P @ phi
    denom = mu + phi @ g
    w = state.w + jnp.outer(g / denom, e)
    inv_mu = 1.0 / mu
    # = (P − g gᵀ/denom)/μ; g gᵀ times a scalar keeps P bitwise symmetric, and
    # multiplying rather than dividing the matrix is cheaper on a CPU
    P = P * inv_mu - jnp.outer(g, g) * (inv_mu / denom)
    return RLSState(w, P, state.mu)


def fit_rls(
    phi_seq: Float[ArrayLike, "N n"],
    y_seq: Float[ArrayLike, "N m"],
    *,
    mu: float = 0.98,
    p0: float = 1e8,
    w0: float | ArrayLike = 1e-6,
    sqrt: bool | None = None,
    return_errors: bool = False,
):
    """Run RLS over a whole sequence with one `lax.scan`.

    **Arguments:**

    - `phi_seq`: regressors, shape (N, n), finite; N ≥ n (fewer samples than features
      leaves the weights undetermined and is an error).
    - `y_seq`: targets, shape (N, m), finite.
    - `mu`, `p0`, `w0`, `sqrt`: as for [`rls_init`][]; the dtype is that of `phi_seq`.
    - `return_errors`: also return the a-priori errors y(k) − w(k−1)ᵀφ(k), shape (N, m).

    **Returns:** the final state (`state.w` holds the weights), and the errors if asked.
    """
    phi_seq = _as_2d("phi_seq", phi_seq)
    y_seq = _as_2d("y_seq", y_seq)
    n_samples, n_features = phi_seq.shape
    if y_seq.shape[0] != n_samples:
        raise ValueError(
            f"`phi_seq` and `y_seq` must have the same number of samples; got "
            f"{n_samples} and {y_seq.shape[0]}."
        )
    if n_samples < n_features:
        raise ValueError(
            f"`phi_seq` has {n_samples} samples, fewer than its {n_features} features "
            f"(hidden units + bias); need samples >= features."
        )
    phi_seq = _check_finite("phi_seq", phi_seq)
    y_seq = _check_finite("y_seq", y_seq).astype(phi_seq.dtype)
    state = rls_init(n_features, y_seq.shape[1], p0, w0, mu, phi_seq.dtype, sqrt=sqrt)
    state, errors = _run_rls(state, phi_seq, y_seq)
    return (state, errors) if return_errors else state


@jax.jit
def _run_rls(state, phi_seq, y_seq):
    def step(state, xs):
        phi, y = xs
        e = y - state.w.T @ phi
        return rls_update(state, phi, y), e

    return jax.lax.scan(step, state, (phi_seq, y_seq))
