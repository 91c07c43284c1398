"""Input validation shared by the public entry points.

Concrete values fail before tracing with a `ValueError` naming the argument and the
allowed range; traced values fail inside `jit` through `eqx.error_if` (whose return
value the caller must use, or the check is dropped).
"""

from __future__ import annotations

import difflib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

THROTTLE_RANGE_DEG = (15.0, 90.0)


def is_traced(x) -> bool:
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(x))


def concrete(x) -> np.ndarray | None:
    """The value of `x` as NumPy if it is known now, `None` if it is a tracer."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def check_range(x, name: str, lo=None, hi=None, *, lo_open=False, unit=""):
    """Check that every element of `x` is finite and within [lo, hi] (or (lo, hi])."""
    rng = f"{'(' if lo_open else '['}{lo if lo is not None else '-inf'}, " \
          f"{hi if hi is not None else 'inf'}]{(' ' + unit) if unit else ''}"
    if is_traced(x):
        x = jnp.asarray(x)
        bad = ~jnp.isfinite(x)
        if lo is not None:
            bad = bad | ((x <= lo) if lo_open else (x < lo))
        if hi is not None:
            bad = bad | (x > hi)
        return eqx.error_if(x, jnp.any(bad), f"{name} must be finite and in {rng}")
    a = np.asarray(x, dtype=float)
    bad = ~np.isfinite(a)
    if lo is not None:
        bad |= (a <= lo) if lo_open else (a < lo)
    if hi is not None:
        bad |= a > hi
    if np.any(bad):
        idx = np.flatnonzero(bad.reshape(-1))[:5]
        vals = a.reshape(-1)[idx]
        where = f" at index {idx.tolist()}" if a.ndim else ""
        raise ValueError(f"{name} must be finite and in {rng}; got {vals.tolist()}{where}")
    return x


def check_throttle(x, name: str = "throttle_deg"):
    return check_range(x, name, *THROTTLE_RANGE_DEG, unit="deg")


def check_fuel(x, name: str = "fuel_kg_s"):
    return check_range(x, name, 0.0, None, unit="kg/s")


def check_dt(dt, name: str = "dt"):
    if is_traced(dt):
        raise ValueError(f"{name} must be a concrete Python float (it fixes the step count)")
    if not np.isfinite(dt) or dt <= 0:
        raise ValueError(f"{name} must be finite and > 0 s, got {dt}")
    return float(dt)


def check_trace(x, name: str):
    """A 1-D trace: a JAX/NumPy array or a Python list of numbers (converted), else a
    `TypeError` naming the argument."""
    if isinstance(x, jax.Array | np.ndarray) or is_traced(x):
        return x
    if isinstance(x, list | tuple):
        try:
            return np.asarray(x, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be a 1-D array of numbers; got a {type(x).__name__} "
                            "with non-numeric items") from None
    if np.ndim(x) == 0 and isinstance(x, int | float | np.number):
        x = x.item() if isinstance(x, np.generic) else x  # no NumPy repr in the message
        raise TypeError(f"{name} must be a 1-D array (one value per sample), got the scalar "
                        f"{x!r}; use e.g. jnp.full(n, {x!r})")
    raise TypeError(f"{name} must be a 1-D array of numbers, got {type(x).__name__}")


def check_noise_key(noise, key, name: str = "key"):
    """Noise needs a key; a key must be a `jax.random` key (not an int seed)."""
    if key is not None:
        if isinstance(key, int | np.integer) or (
                not is_traced(key) and np.ndim(key) == 0
                and not jax.dtypes.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key)):
            if isinstance(key, int | np.integer):
                raise TypeError(f"{name} must be a jax.random key such as "
                                f"jax.random.key({int(key)}), got the integer {int(key)}")
            raise TypeError(f"{name} must be a jax.random key such as jax.random.key(seed), "
                            f"got a scalar of dtype {jnp.asarray(key).dtype}")
        dtype = getattr(key, "dtype", None)
        if dtype is not None and not jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key) and not (
                dtype == jnp.uint32 and np.shape(key)[-1:] == (2,)):
            raise TypeError(f"{name} must be a jax.random key (jax.random.key(seed)), got an "
                            f"array of dtype {dtype} and shape {np.shape(key)}")
    if key is None and not is_traced(noise):
        level = np.asarray(noise, dtype=float)
        if np.any(level != 0):
            raise ValueError(f"noise={level.tolist()} needs a key: pass key=jax.random.key(seed) "
                             "(without one the sensors would be noise-free)")
    if not is_traced(noise):
        check_range(noise, "noise", 0.0, None)
    return noise


def did_you_mean(name, allowed, *, cutoff: float = 0.6) -> str:
    """`"; did you mean 'x'?"` for the closest of `allowed` to `name` (case-insensitive),
    or `""` when none is close."""
    lower = {str(a).lower(): a for a in allowed}
    hit = difflib.get_close_matches(str(name).lower(), list(lower), n=1, cutoff=cutoff)
    return f"; did you mean {lower[hit[0]]!r}?" if hit else ""
