"""ROC, AUC, TDR at a FAR and the minimum detectable fault (docs/scoring.md; the protocol in the
`_metrics` module docstring)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from .._checks import as_float as _as_float
from .._checks import check_range as _check_range
from ._masks import _ANY_CLASS, _check_labels, _check_per_sample, _protocol, _ratio, _scored

# ---------------------------------------------------------------- ROC


class RocCounts(eqx.Module):
    """Per-threshold detection counts of one scenario (sum over scenarios to pool).

    **Fields:**

    - `thresholds`: shape `(T,)`.
    - `n_detected`: scored faulty samples with `score > threshold`, shape `(T,)`.
    - `n_false_alarms`: scored fault-free samples with `score > threshold`, shape `(T,)`.
    - `n_faulty`, `n_fault_free`: the denominators (scalars).
    """

    thresholds: Float[Array, " t"]
    n_detected: Int[Array, " t"]
    n_false_alarms: Int[Array, " t"]
    n_faulty: Int[Array, ""]
    n_fault_free: Int[Array, ""]


def _roc_counts(score, labels, thresholds, warmup, grace):
    scored = _scored(labels, warmup, grace)
    faulty = scored & (labels != 0)
    free = scored & (labels == 0)
    over = score[None, :] > thresholds[:, None]
    return RocCounts(
        thresholds=thresholds,
        n_detected=jnp.sum(over & faulty[None, :], axis=1),
        n_false_alarms=jnp.sum(over & free[None, :], axis=1),
        n_faulty=jnp.sum(faulty),
        n_fault_free=jnp.sum(free),
    )


def roc_counts(
    score: ArrayLike,
    labels: ArrayLike,
    thresholds: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
) -> RocCounts:
    """Detection counts of the alarm `score > threshold` at every threshold of a grid.

    **Arguments:**

    - `score`: a scalar detection statistic per sample, shape `(N,)` (e.g. ε of eq. 17,
      `band_exceedance`, a CUSUM statistic).
    - `labels`: true labels, shape `(N,)`.
    - `thresholds`: the grid, shape `(T,)` (any order; ±inf allowed).
    - `warmup`, `grace`: see the module docstring.

    **Returns:**

    A `RocCounts`. Works under `jit` and `vmap`.
    """
    labels = _check_labels(labels, _ANY_CLASS)
    score = _as_float(_check_per_sample("score", score, labels.shape[0]))
    thresholds = _as_float(thresholds)
    if thresholds.ndim != 1:
        raise ValueError(f"thresholds must be 1-D, got shape {thresholds.shape}")
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_roc_counts)(score, labels, thresholds, warmup, grace)


def roc_from_counts(counts: RocCounts) -> tuple[Float[Array, " t"], Float[Array, " t"]]:
    """`(far, tdr)` per threshold, pooling over any leading (scenario) axes of `counts`."""
    nd = counts.n_detected.reshape(-1, counts.n_detected.shape[-1]).sum(0)
    nf = counts.n_false_alarms.reshape(-1, counts.n_false_alarms.shape[-1]).sum(0)
    return _ratio(nf, jnp.sum(counts.n_fault_free)), _ratio(nd, jnp.sum(counts.n_faulty))


def roc_curve(
    score: ArrayLike,
    labels: ArrayLike,
    thresholds: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
) -> tuple[Float[Array, " t"], Float[Array, " t"]]:
    """The ROC of one scenario: `(far, tdr)` at each threshold (alarm = score > threshold).

    Pool several scenarios with `roc_from_counts(jax.vmap(roc_counts, ...)(...))`.
    """
    return roc_from_counts(roc_counts(score, labels, thresholds, warmup=warmup, grace=grace))


def _roc_auc(far, tdr):
    zero = jnp.zeros((1,), far.dtype)
    one = jnp.ones((1,), far.dtype)
    x = jnp.concatenate([zero, far, one])
    y = jnp.concatenate([zero, tdr, one])
    order = jnp.lexsort((y, x))
    x, y = x[order], y[order]
    return jnp.sum(0.5 * (x[1:] - x[:-1]) * (y[1:] + y[:-1]))


def roc_auc(far: ArrayLike, tdr: ArrayLike) -> Float[Array, ""]:
    """Area under an ROC given by points `(far, tdr)`.

    The points are sorted by FAR (then TDR), the end points (0, 0) and (1, 1) are added,
    and the trapezoid rule is applied. With a grid that contains every distinct score (and
    ±inf) this equals `sklearn.metrics.roc_auc_score`. NaN points are not allowed (they
    mean an empty class). Works under `jit`.
    """
    far = _as_float(far)
    tdr = _as_float(tdr)
    if far.shape != tdr.shape or far.ndim != 1:
        raise ValueError(f"far and tdr must be 1-D of one shape, got {far.shape}, {tdr.shape}")
    return eqx.filter_jit(_roc_auc)(far, tdr)


def tdr_at_far(far: ArrayLike, tdr: ArrayLike, target: float = 0.01) -> Float[Array, ""]:
    """The largest TDR among ROC points with FAR <= `target` (0 if none; no interpolation)."""
    far = _as_float(far)
    tdr = _as_float(tdr)
    ok = far <= target
    return jnp.max(jnp.where(ok, tdr, 0.0), initial=0.0)


# ---------------------------------------------------------------- minimum detectable fault


def minimum_detectable_fault(
    magnitude: ArrayLike,
    detected: ArrayLike,
    far: ArrayLike,
    *,
    min_detected: float = 0.9,
    max_far: float = 0.01,
    monotone: bool = False,
) -> float | None:
    """The minimum detectable fault (docs/scoring.md) of one fault type from a sweep's table.

    Rows are scenarios of that fault type (all schedules and seeds). A scenario succeeds
    when its event was detected and its own FAR is <= `max_far` (a NaN FAR fails). Rows are
    grouped by |magnitude| (zero magnitudes, i.e. no fault, are ignored), and the MDF is the
    smallest |f| whose success fraction is >= `min_detected`. With `monotone=True` every
    larger magnitude must pass as well (guards against a lucky small magnitude).

    **Arguments:**

    - `magnitude`: shape `(S,)`, signed fault magnitudes.
    - `detected`: shape `(S,)`, per-scenario event detected.
    - `far`: shape `(S,)`, per-scenario false alarm rate.
    - `min_detected`: in (0, 1], default 0.9; `max_far`: in [0, 1], default 0.01.

    **Returns:**

    The MDF as a float, or None if no magnitude qualifies. (NumPy; not for `jit`.)
    """
    mag = np.abs(np.asarray(magnitude, dtype=float))
    det = np.asarray(detected, dtype=bool)
    far = np.asarray(far, dtype=float)
    if not (mag.ndim == 1 and mag.shape == det.shape == far.shape):
        raise ValueError(
            f"magnitude, detected and far must be 1-D of one shape, got {mag.shape}, "
            f"{det.shape}, {far.shape}"
        )
    _check_range("min_detected", min_detected, 0.0, 1.0, low_closed=False, high_closed=True)
    _check_range("max_far", max_far, 0.0, 1.0, low_closed=True, high_closed=True)
    ok = det & (far <= max_far)  # NaN <= x is False
    levels = np.unique(mag[mag > 0])
    passes = np.array([ok[mag == m].mean() >= min_detected for m in levels], dtype=bool)
    if monotone:
        passes = np.flip(np.logical_and.accumulate(np.flip(passes)))
    return float(levels[passes][0]) if passes.any() else None
