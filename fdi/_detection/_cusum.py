"""A two-sided CUSUM detector on residual channels (Page's test), as a `lax.scan`.

Per channel c, with drift ν_c >= 0 and threshold h_c > 0, starting from g⁺ = g⁻ = 0:

    g⁺(k) = max(0, g⁺(k-1) + r_c(k) - ν_c)      (accumulates positive deviations)
    g⁻(k) = max(0, g⁻(k-1) - r_c(k) - ν_c)      (accumulates negative deviations)
    flag_c(k) = g⁺(k) > h_c  or  g⁻(k) > h_c

Reset semantics (the `reset` argument):

- `"zero"` (default, the textbook restart): after a side of a channel crosses its threshold
  at sample k, that side's statistic restarts from 0 at sample k + 1; the reported g(k) is
  the value before the reset (so it shows the crossing). The other side, and the other
  channels, are not touched. Under a persistent fault the alarm is a pulse train, one
  pulse every time the statistic re-accumulates past h: use it for per-event detection and
  delay, and expect a per-sample TDR well below 1.
- `"none"`: no reset; the statistic keeps accumulating, so the alarm stays on while the
  deviation lasts and decays at rate ν after it ends.

The residual should be centred (zero mean when fault-free); subtract a fault-free bias
before calling. ν is typically half the smallest shift to detect and h sets the FAR/delay
trade-off.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._checks import as_float as _as_float
from .._checks import check_range as _check_range

_RESETS = ("zero", "none")


class Cusum(eqx.Module):
    """CUSUM statistics and alarms of one scenario.

    **Fields:**

    - `g_pos`, `g_neg`: the upper and lower statistics, shape `(N, n_out)`, in the
      residual's units (before any reset at that sample).
    - `flags`: shape `(N, n_out)`, a side of the channel is over its threshold.
    - `alarm`: shape `(N,)`, any channel flagged.
    """

    g_pos: Float[Array, "n n_out"]
    g_neg: Float[Array, "n n_out"]
    flags: Bool[Array, "n n_out"]
    alarm: Bool[Array, " n"]


def cusum(
    residuals: ArrayLike,
    *,
    drift: ArrayLike,
    threshold: ArrayLike,
    reset: str = "zero",
) -> Cusum:
    """Run a two-sided CUSUM on every residual channel.

    **Arguments:**

    - `residuals`: shape `(N, n_out)` (or `(N,)` for one channel); raw or filtered.
    - `drift`: ν >= 0, a scalar or one per channel `(n_out,)`.
    - `threshold`: h > 0, a scalar or one per channel.
    - `reset`: `"zero"` (restart a side from 0 after it alarms) or `"none"`; see the module
      docstring.

    **Returns:**

    A `Cusum`. Works under `jit` and `vmap` (drift and threshold may be batched).

    **Raises:**

    `ValueError` for a negative drift, a non-positive threshold, a shape that does not
    broadcast to the channels, or an unknown `reset`.
    """
    if reset not in _RESETS:
        raise ValueError(f"reset must be one of {_RESETS}, got {reset!r}")
    r = _as_float(residuals)
    if r.ndim == 1:
        r = r[:, None]
    if r.ndim != 2:
        raise ValueError(f"residuals must have shape (samples, channels), got {r.shape}")
    n_out = r.shape[1]
    drift = _check_range("drift", drift, 0.0, np.inf, low_closed=True, high_closed=False)
    threshold = _check_range(
        "threshold", threshold, 0.0, np.inf, low_closed=False, high_closed=False
    )
    for name, v in (("drift", drift), ("threshold", threshold)):
        if jnp.ndim(v) > 1 or (jnp.ndim(v) == 1 and jnp.shape(v)[0] not in (1, n_out)):
            raise ValueError(
                f"{name} must be a scalar or have shape ({n_out},), got {jnp.shape(v)}"
            )
    dtype = jnp.result_type(r, drift, threshold)
    r = r.astype(dtype)
    nu = jnp.broadcast_to(jnp.asarray(drift, dtype), (n_out,))
    h = jnp.broadcast_to(jnp.asarray(threshold, dtype), (n_out,))

    def step(carry, r_k):
        gp, gn = carry
        gp = jnp.maximum(0.0, gp + r_k - nu)
        gn = jnp.maximum(0.0, gn - r_k - nu)
        fp, fn = gp > h, gn > h
        if reset == "zero":
            carry = (jnp.where(fp, 0.0, gp), jnp.where(fn, 0.0, gn))
        else:
            carry = (gp, gn)
        return carry, (gp, gn, fp | fn)

    zeros = jnp.zeros((n_out,), dtype)
    _, (gp, gn, flags) = jax.lax.scan(step, (zeros, zeros), r)
    return Cusum(g_pos=gp, g_neg=gn, flags=flags, alarm=jnp.any(flags, axis=1))
