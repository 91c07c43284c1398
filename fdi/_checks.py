"""Input checks shared by the `fdi` modules.

A concrete value that breaks a rule fails before tracing with a `ValueError` naming the
argument and the allowed range; a traced value (inside `jit`, `vmap` or `grad`, e.g. a
filter constant that is vmapped or differentiated over) fails through `eqx.error_if`,
whose return value the caller must use, or the check is dropped.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from mvem_jax._checks import concrete as concrete
from mvem_jax._checks import did_you_mean as did_you_mean
from mvem_jax._checks import is_traced as is_traced


def check_range(name, value, low, high, *, low_closed: bool, high_closed: bool):
    """Check `low <(=) value <(=) high` elementwise; returns `value` (use the result)."""
    lb = "[" if low_closed else "("
    rb = "]" if high_closed else ")"
    msg = f"{name} must be in {lb}{low}, {high}{rb}"
    if isinstance(value, list | tuple):
        value = np.asarray(value, dtype=float)
    conc = concrete(value)
    if conc is not None:
        ok_lo = conc >= low if low_closed else conc > low
        ok_hi = conc <= high if high_closed else conc < high
        if conc.size == 0 or not np.all(ok_lo & ok_hi):
            raise ValueError(f"{msg}, got {conc.tolist()}")
        return value
    value = jnp.asarray(value)
    bad_lo = value < low if low_closed else value <= low
    bad_hi = value > high if high_closed else value >= high
    return eqx.error_if(value, jnp.any(bad_lo | bad_hi), msg)


def check_nonneg_int(name, value):
    """A non-negative integer (Python int or integer array); returns it."""
    conc = concrete(value)
    if conc is not None:
        if conc.ndim != 0 or not (np.issubdtype(conc.dtype, np.integer)) or conc < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        return value
    return eqx.error_if(value, value < 0, f"{name} must be a non-negative integer")


def as_float(x) -> Array:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.inexact):
        x = x.astype(jnp.result_type(float))
    return x
