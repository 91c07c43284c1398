"""Min/max scaling to [0, 1] (the paper's eq. 14), plus the small input checks the model
library shares (finite data, 2-D shapes), so that every file raises the same named errors.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

# ---------------------------------------------------------------------------------------
# shared checks (private; used by the other model files)
# ---------------------------------------------------------------------------------------


def _is_concrete(x) -> bool:
    """True when `x` holds values now (not a tracer inside jit/vmap/grad)."""
    return not isinstance(x, jax.core.Tracer)


def _as_2d(name: str, x: ArrayLike) -> Array:
    """`x` as a 2-D floating array, or a ValueError naming `name`."""
    x = jnp.asarray(x)
    if x.ndim == 1:
        raise ValueError(
            f"`{name}` must be 2-D with shape (samples, channels); got shape {x.shape}. "
            f"For a single channel use `{name}[:, None]`."
        )
    if x.ndim != 2:
        raise ValueError(
            f"`{name}` must be 2-D with shape (samples, channels); got shape {x.shape}."
        )
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    return x


def _check_finite(name: str, x: Array) -> Array:
    """Raise a ValueError naming `name` if `x` holds NaN or inf.

    Concrete arrays are checked now (a ValueError); traced arrays get an `eqx.error_if`
    whose return value the caller must use.
    """
    if _is_concrete(x):
        bad = ~np.isfinite(np.asarray(x))
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])
            raise ValueError(
                f"`{name}` must be finite (no NaN or inf); found {int(bad.sum())} non-finite "
                f"value(s), first at row(s) {rows[:5].tolist()}."
            )
        return x
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"`{name}` must be finite (no NaN/inf).")


# ---------------------------------------------------------------------------------------
# the scaler
# ---------------------------------------------------------------------------------------


class MinMaxScaler(eqx.Module):
    """Per-column affine map to [0, 1] on the training data: z = (x − lo) / (hi − lo).

    A constant column (hi == lo) would divide by zero; there the span is taken as 1, so
    that column maps to z = x − lo (0 on the training data) and `inverse` still undoes
    `transform` exactly. Values outside the training range map outside [0, 1] (no clipping):
    the model sees that it is extrapolating, and the detector can see it too.

    `transform` and `inverse` act on any array whose last axis is the column axis, so one
    sample (d,) and a series (N, d) both work, under `jit`, `vmap` and `grad`.
    """

    lo: Float[Array, " d"] = eqx.field(converter=jnp.asarray)
    """Training minimum per column (the column's own unit)."""
    hi: Float[Array, " d"] = eqx.field(converter=jnp.asarray)
    """Training maximum per column (the column's own unit)."""

    def __check_init__(self):
        if self.lo.shape != self.hi.shape or self.lo.ndim != 1:
            raise ValueError(
                f"`lo` and `hi` must be 1-D of the same shape; got {self.lo.shape} and "
                f"{self.hi.shape}."
            )
        if _is_concrete(self.lo) and _is_concrete(self.hi):
            if np.any(np.asarray(self.hi) < np.asarray(self.lo)):
                raise ValueError("`hi` must be >= `lo` in every column.")

    @property
    def span(self) -> Float[Array, " d"]:
        """hi − lo, with 1 in constant columns (see the class docstring)."""
        span = self.hi - self.lo
        return jnp.where(span > 0, span, jnp.ones_like(span))

    def transform(self, x: Float[ArrayLike, "... d"]) -> Float[Array, "... d"]:
        """**Arguments:** `x`, values in original units, last axis = columns.

        **Returns:** the scaled values (in [0, 1] on the training data).
        """
        return (jnp.asarray(x) - self.lo) / self.span

    def inverse(self, z: Float[ArrayLike, "... d"]) -> Float[Array, "... d"]:
        """**Arguments:** `z`, scaled values, last axis = columns.

        **Returns:** the values in original units.
        """
        return jnp.asarray(z) * self.span + self.lo


def fit_scaler(x: Float[ArrayLike, "N d"], *, name: str = "x") -> MinMaxScaler:
    """Fit a [`MinMaxScaler`][] to the column minima and maxima of `x` (paper eq. 14).

    **Arguments:**

    - `x`: training data, shape (samples, columns), finite.
    - `name`: the argument name used in error messages.

    **Returns:** the scaler. Raises a ValueError naming `name` for a non-2-D, empty or
    non-finite `x`.
    """
    x = _as_2d(name, x)
    if x.shape[0] < 1:
        raise ValueError(f"`{name}` must have at least one sample; got shape {x.shape}.")
    x = _check_finite(name, x)
    return MinMaxScaler(jnp.min(x, axis=0), jnp.max(x, axis=0))
