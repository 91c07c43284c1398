"""K-means centres (k-means++ initialisation, restarts, Lloyd iterations) and the
p-nearest-centres width rule, in JAX."""

from __future__ import annotations

import functools as ft
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PRNGKeyArray

from ._scaling import _as_2d, _check_finite


class KMeansResult(NamedTuple):
    """What [`kmeans`][] returns."""

    centres: Float[Array, "k d"]
    """Cluster centres."""
    labels: Int[Array, " N"]
    """Index of the nearest centre for each sample."""
    inertia: Float[Array, ""]
    """Sum of squared distances of the samples to their nearest centre."""
    n_iter: Int[Array, ""]
    """Lloyd iterations used by the best restart."""


def _sq_dists(x: Array, c: Array) -> Array:
    # ‖x‖² − 2 x·c + ‖c‖²: O(N k) memory rather than O(N k d); clipped at 0 against
    # rounding. Final inertias are recomputed exactly from differences.
    d2 = jnp.sum(x**2, axis=1)[:, None] - 2.0 * (x @ c.T) + jnp.sum(c**2, axis=1)[None, :]
    return jnp.maximum(d2, 0.0)


def _kmeans_pp(key: PRNGKeyArray, x: Array, k: int, n_trials: int) -> Array:
    """Greedy k-means++ (Arthur & Vassilvitskii 2007; the variant scikit-learn uses):
    each new centre is the best, by resulting potential, of `n_trials` candidates drawn
    with probability ∝ squared distance to the nearest centre chosen so far."""
    n = x.shape[0]
    # All random numbers up front: one RNG call compiles much faster than one per step.
    draws = jax.random.uniform(key, (k, n_trials), x.dtype)
    first = jnp.minimum((draws[0, 0] * n).astype(jnp.int32), n - 1)
    centres = jnp.zeros((k, x.shape[1]), x.dtype).at[0].set(x[first])
    closest = _sq_dists(x, x[first][None])[:, 0]

    def body(i, carry):
        centres, closest = carry
        # Inverse-CDF draws ∝ closest; if every point already coincides with a chosen
        # centre (total 0), draw uniformly instead.
        cdf = jnp.cumsum(closest)
        total = cdf[-1]
        # index of the first cdf entry above each draw (a comparison count compiles far
        # faster than jnp.searchsorted's loop)
        by_weight = jnp.sum(cdf[None, :] <= (draws[i] * total)[:, None], axis=1)
        uniform = (draws[i] * n).astype(jnp.int32)
        cand = jnp.clip(jnp.where(total > 0, by_weight, uniform), 0, n - 1)
        d2_cand = _sq_dists(x, x[cand])  # (N, n_trials)
        new_closest = jnp.minimum(closest[:, None], d2_cand)
        best = jnp.argmin(jnp.sum(new_closest, axis=0))
        return centres.at[i].set(x[cand[best]]), new_closest[:, best]

    centres, _ = jax.lax.fori_loop(1, k, body, (centres, closest))
    return centres


def _lloyd(x: Array, centres: Array, max_iter: int, tol: Array):
    k = centres.shape[0]

    def assign_and_update(c):
        d2 = _sq_dists(x, c)
        labels = jnp.argmin(d2, axis=1)
        counts = jax.ops.segment_sum(jnp.ones(x.shape[0], x.dtype), labels, k)
        sums = jax.ops.segment_sum(x, labels, k)
        means = sums / jnp.maximum(counts, 1.0)[:, None]
        # Empty clusters take the samples farthest from their current centre (as
        # scikit-learn does), the j-th empty cluster the j-th farthest sample.
        empty = counts == 0
        far = jax.lax.top_k(jnp.min(d2, axis=1), k)[1]
        rank = jnp.clip(jnp.cumsum(empty) - 1, 0, k - 1)
        return jnp.where(empty[:, None], x[far[rank]], means)

    def cond(carry):
        _, shift, it = carry
        return (it < max_iter) & (shift > tol)

    def body(carry):
        c, _, it = carry
        new = assign_and_update(c)
        return new, jnp.sum((new - c) ** 2), it + 1

    inf = jnp.asarray(jnp.inf, x.dtype)
    c, _, n_iter = jax.lax.while_loop(cond, body, (centres, inf, jnp.asarray(0)))
    # A final assignment so that labels and inertia belong to the returned centres.
    labels = jnp.argmin(_sq_dists(x, c), axis=1)
    inertia = jnp.sum((x - c[labels]) ** 2)
    return c, labels, inertia, n_iter


@ft.partial(jax.jit, static_argnames=("k", "n_init", "max_iter"))
def _kmeans(x, key, k, n_init, max_iter, tol):
    # scikit-learn's tolerance is relative to the data's mean per-feature variance.
    tol_abs = tol * jnp.mean(jnp.var(x, axis=0))
    n_trials = 2 + int(math.log(k))

    def one(key):
        c0 = _kmeans_pp(key, x, k, n_trials)
        return _lloyd(x, c0, max_iter, tol_abs)

    # Restarts one after another (lax.map): vmapped while-loops would all run until the
    # slowest restart converges, and compiled ~1.5x slower here.
    cs, labels, inertias, n_iters = jax.lax.map(one, jax.random.split(key, n_init))
    best = jnp.argmin(inertias)
    return KMeansResult(cs[best], labels[best], inertias[best], n_iters[best])


def kmeans(
    x: Float[ArrayLike, "N d"],
    k: int,
    *,
    key: PRNGKeyArray,
    n_init: int = 10,
    max_iter: int = 300,
    tol: float = 1e-4,
) -> KMeansResult:
    """K-means clustering: k-means++ seeding, `n_init` restarts, Lloyd
    iterations in a `lax.while_loop`; the restart with the smallest inertia wins.

    **Arguments:**

    - `x`: samples, shape (N, d), finite, N ≥ k.
    - `k`: number of clusters (hidden units), ≥ 1.
    - `key`: a JAX PRNG key (the result is a deterministic function of it).
    - `n_init`: restarts, ≥ 1.
    - `max_iter`: Lloyd iterations per restart, ≥ 1.
    - `tol`: stop when the squared centre shift falls below `tol` × the mean per-feature
      variance of `x` (scikit-learn's convention).

    **Returns:** a [`KMeansResult`][] (centres, labels, inertia, n_iter).

    Works under `jit` with `k`, `n_init`, `max_iter` static (data checks then run as
    `eqx.error_if`).
    """
    x = _as_2d("x", x)
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"`k` (number of centres) must be an integer >= 1; got {k!r}.")
    if x.shape[0] < k:
        raise ValueError(
            f"`x` has {x.shape[0]} samples, fewer than `k` = {k} centres; need N >= k."
        )
    if n_init < 1:
        raise ValueError(f"`n_init` must be >= 1; got {n_init}.")
    if max_iter < 1:
        raise ValueError(f"`max_iter` must be >= 1; got {max_iter}.")
    if not tol >= 0:
        raise ValueError(f"`tol` must be >= 0; got {tol}.")
    x = _check_finite("x", x)
    return _kmeans(x, key, int(k), int(n_init), int(max_iter), jnp.asarray(tol, x.dtype))


def p_nearest_widths(
    centres: Float[ArrayLike, "H d"], p: int = 2, *, shared: bool = False
) -> Float[Array, " *H"]:
    """The p-nearest-centres width rule (Moody & Darken 1989).

    σ_i = sqrt(mean over the p centres nearest to c_i (other than c_i) of ‖c_i − c_j‖²).

    **Arguments:**

    - `centres`: (H, d), H ≥ 2.
    - `p`: neighbours per centre, 1 ≤ p ≤ H − 1.
    - `shared`: return one width for all units, the mean of the σ_i (the paper: "all
      Gaussian functions ... used the same width").

    **Returns:** σ, shape (H,), or a scalar with `shared=True`. Coincident centres give
    σ_i = 0, which [`RBFNetwork`][] rejects; a shared width is 0 only if all coincide.
    Differentiable with respect to `centres` where the neighbour sets do not change.
    """
    centres = jnp.asarray(centres)
    if centres.ndim != 2:
        raise ValueError(f"`centres` must have shape (H, d); got {centres.shape}.")
    n = centres.shape[0]
    if n < 2:
        raise ValueError(
            "`centres` must hold at least 2 centres for the p-nearest rule; with one "
            "centre, choose its width directly."
        )
    if not isinstance(p, (int, np.integer)) or not 1 <= p <= n - 1:
        raise ValueError(f"`p` must be an integer in [1, {n - 1}] (H - 1); got {p!r}.")
    return _p_nearest(centres, int(p), bool(shared))


@ft.partial(jax.jit, static_argnames=("p", "shared"))
def _p_nearest(centres, p, shared):
    n = centres.shape[0]
    d2 = jnp.sum((centres[:, None, :] - centres[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(jnp.eye(n, dtype=bool), jnp.inf, d2)
    nearest = -jax.lax.top_k(-d2, p)[0]
    sigma = jnp.sqrt(jnp.mean(nearest, axis=1))
    return jnp.mean(sigma) if shared else sigma
