"""Input checks and sample masks shared by the scoring modules (`_metrics`, `_events`,
`_roc`, `_design`): label and per-sample checks, warm-up and grace masks, safe ratios.

The protocol they implement is stated once, in `fdi._scoring._metrics`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool

from .._checks import check_nonneg_int as _check_nonneg_int
from .._checks import check_range as _check_range
from .._checks import concrete as _concrete

DEFAULT_MAX_EVENTS: int = 16


# ---------------------------------------------------------------- input checks
# Public functions validate (ValueError on concrete bad input, `eqx.error_if` on traced
# input) and then call a private compiled core: eager calls then cost one dispatch instead
# of dozens of op-by-op ones, and under an outer `jit`/`vmap` the cores simply inline.

_ANY_CLASS = np.iinfo(np.int32).max  # label check where the number of classes is irrelevant


def _check_labels(labels, n_classes: int, name: str = "labels") -> Array:
    labels = jnp.asarray(labels)
    if labels.ndim != 1 or not jnp.issubdtype(labels.dtype, jnp.integer):
        raise ValueError(
            f"{name} must be a 1-D integer array (one class index per sample), got shape "
            f"{labels.shape} and dtype {labels.dtype}"
        )
    if labels.shape[0] == 0:
        raise ValueError(f"{name} must have at least one sample")
    conc = _concrete(labels)
    if conc is not None and (conc.min() < 0 or conc.max() >= n_classes):
        raise ValueError(
            f"{name} must be in 0..{n_classes - 1} (FAULT_CLASSES order), got values in "
            f"{conc.min()}..{conc.max()}"
        )
    return labels


def _check_per_sample(name, x, n: int) -> Array:
    x = jnp.asarray(x)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) like labels, got {x.shape}")
    return x


def _protocol(warmup, grace) -> tuple[Array, Array]:
    warmup = jnp.asarray(_check_nonneg_int("warmup", warmup))
    grace = jnp.asarray(_check_nonneg_int("grace", grace))
    return warmup, grace


def _check_dt(dt) -> Array:
    return jnp.asarray(_check_range("dt", dt, 0.0, np.inf, low_closed=False, high_closed=False))


def _ratio(num, den):
    num = jnp.asarray(num, jnp.result_type(float))
    return jnp.where(den > 0, num / jnp.maximum(den, 1), jnp.nan)


# ---------------------------------------------------------------- masks


def _grace(labels, grace):
    k = jnp.arange(labels.shape[0])
    # Index of the most recent faulty sample at or before k (-1 if none).
    last_faulty = jax.lax.cummax(jnp.where(labels != 0, k, -1))
    return (labels == 0) & (last_faulty >= 0) & (k - last_faulty <= grace)


def _scored(labels, warmup, grace):
    return (jnp.arange(labels.shape[0]) >= warmup) & ~_grace(labels, grace)


def grace_mask(labels: ArrayLike, grace: int) -> Bool[Array, " n"]:
    """Fault-free samples within `grace` samples after the end of a fault event.

    **Arguments:**

    - `labels`: true labels, shape `(N,)`.
    - `grace`: G >= 0.

    **Returns:**

    Boolean, shape `(N,)`: True at k when l(k) = 0 and k_off <= k < k_off + G for some
    event end k_off.
    """
    labels = _check_labels(labels, _ANY_CLASS)
    _, grace = _protocol(0, grace)
    return eqx.filter_jit(_grace)(labels, grace)


def scored_mask(labels: ArrayLike, *, warmup: int = 0, grace: int = 0) -> Bool[Array, " n"]:
    """The samples that are scored: not in the warm-up and not in a grace window.

    **Arguments:**

    - `labels`: true labels, shape `(N,)`.
    - `warmup`: W >= 0, samples at the start left out.
    - `grace`: G >= 0 (see `grace_mask`).

    **Returns:**

    Boolean, shape `(N,)`.
    """
    labels = _check_labels(labels, _ANY_CLASS)
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_scored)(labels, warmup, grace)
