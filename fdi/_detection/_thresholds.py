"""Thresholds and detection: per-output two-sided bands on the filtered residuals.

A channel is *outside* its band at sample k when e_f,c(k) < lower_c or e_f,c(k) > upper_c
(strict: a value on the bound is inside). With the N-consecutive rule a channel is *flagged*
at k only when it has been outside its band at k and at the N-1 samples before it, so a run
of outside samples shorter than N never alarms, and a longer run alarms from its N-th sample
on (N - 1 samples of added delay). The detector *alarms* when any channel is flagged.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._checks import as_float as _as_float
from .._checks import check_range as _check_range
from .._checks import concrete as _concrete


class Thresholds(eqx.Module):
    """Per-output detection bands [lower, upper] on the filtered residuals.

    **Fields:**

    - `lower`: lower bounds, shape `(n_out,)`, in the residual's units (for the paper, the
      outputs scaled to [0, 1]).
    - `upper`: upper bounds, shape `(n_out,)`; `lower < upper` elementwise.

    Construction raises `ValueError` if the shapes differ, are not 1-D, or (for concrete
    values) some `lower >= upper`. Traced values (a `vmap` over thresholds) are not checked.
    """

    lower: Float[Array, " n_out"] = eqx.field(converter=_as_float)
    upper: Float[Array, " n_out"] = eqx.field(converter=_as_float)

    def __check_init__(self):
        if self.lower.ndim != 1 or self.lower.shape != self.upper.shape:
            raise ValueError(
                "Thresholds lower and upper must be 1-D arrays of the same shape (n_out,); "
                f"got lower {self.lower.shape} and upper {self.upper.shape}"
            )
        lo, hi = _concrete(self.lower), _concrete(self.upper)
        if lo is not None and hi is not None and not np.all(lo < hi):
            bad = np.flatnonzero(~(lo < hi)).tolist()
            raise ValueError(
                f"Thresholds need lower < upper on every channel; channels {bad} violate it "
                f"(lower {lo.tolist()}, upper {hi.tolist()})"
            )

    @classmethod
    def symmetric(cls, half_width: ArrayLike) -> "Thresholds":
        """Bands [-h, h] from per-channel half-widths `h > 0`, shape `(n_out,)`."""
        h = _as_float(half_width)
        return cls(lower=-h, upper=h)

    @property
    def n_out(self) -> int:
        """The number of residual channels."""
        return self.lower.shape[0]


def paper_thresholds() -> Thresholds:
    """The paper's hand-chosen detection thresholds (section 6, discussion of Fig. 25).

    On the modelling errors of outputs scaled to [0, 1] (eq. 14), in the order speed,
    pressure, temperature, afr: speed ±0.008, pressure [-0.018, +0.065], temperature ±0.01,
    afr [-0.06, +0.18].

    **Returns:**

    A `Thresholds` with `n_out = 4`.
    """
    return Thresholds(
        lower=[-0.008, -0.018, -0.01, -0.06],
        upper=[0.008, 0.065, 0.01, 0.18],
    )


def thresholds_from_fault_free(
    residuals: ArrayLike,
    *,
    quantile: float = 0.999,
    margin: float = 0.1,
    mask: ArrayLike | None = None,
) -> Thresholds:
    """Detection bands chosen from fault-free filtered residuals (no hand-tuned constants).

    Per channel, upper = q_hi + margin·|q_hi| and lower = q_lo - margin·|q_lo|, where q_hi
    is the `quantile` and q_lo the `1 - quantile` quantile of the fault-free residual (linear
    interpolation). This is the Fault Diagnosis Toolbox habit of a threshold at a relative
    margin above the largest fault-free residual (its examples use J = 1.1·max|r|, i.e.
    quantile 1, margin 0.1), one side at a time so that biased or skewed residuals get
    asymmetric bands like the paper's. Both bounds move away from each other, so the margin
    always widens the band. With the defaults (quantile 0.999, margin 0.1) about 0.1 % of
    the calibration samples lie beyond each bound of a channel before the margin, and fewer
    after it; the detector's false-alarm rate on fresh data (any of the channels) must still
    be measured, not assumed.

    **Arguments:**

    - `residuals`: fault-free filtered residuals, shape `(..., N, n_out)`; all leading axes
      are pooled (e.g. several fault-free scenarios). Leave the filter's warm-up out (slice
      it off or use `mask`).
    - `quantile`: in (0.5, 1].
    - `margin`: the relative margin, >= 0.
    - `mask`: optional boolean array of shape `residuals.shape[:-1]`; only samples where it
      is True are used (e.g. `(labels == 0) & (k >= warmup)`).

    **Returns:**

    A `Thresholds` with `n_out = residuals.shape[-1]`. Works under `jit`.

    **Raises:**

    `ValueError` for an out-of-range `quantile` or `margin`, a `mask` of the wrong shape,
    or (concrete inputs) a channel whose residual has no spread, so that lower == upper.
    """
    r = _as_float(residuals)
    if r.ndim < 2:
        raise ValueError(f"residuals must have shape (..., samples, channels), got {r.shape}")
    quantile = _check_range("quantile", quantile, 0.5, 1.0, low_closed=False, high_closed=True)
    margin = _check_range("margin", margin, 0.0, np.inf, low_closed=True, high_closed=False)
    n_out = r.shape[-1]
    r = r.reshape(-1, n_out)
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        if mask.size != r.shape[0] or mask.shape != jnp.shape(residuals)[:-1]:
            raise ValueError(
                f"mask must have shape {jnp.shape(residuals)[:-1]} (residuals without the "
                f"channel axis), got {mask.shape}"
            )
        r = jnp.where(mask.reshape(-1, 1), r, jnp.nan)
    q_hi = jnp.nanquantile(r, quantile, axis=0)
    q_lo = jnp.nanquantile(r, 1 - quantile, axis=0)
    return Thresholds(lower=q_lo - margin * jnp.abs(q_lo), upper=q_hi + margin * jnp.abs(q_hi))


def _check_channels(filtered: Array, thresholds: Thresholds) -> Array:
    if filtered.ndim == 1:
        filtered = filtered[:, None]
    if filtered.ndim != 2:
        raise ValueError(
            f"filtered residuals must have shape (samples, channels), got {filtered.shape}"
        )
    if not isinstance(thresholds, Thresholds):
        raise ValueError(f"thresholds must be a Thresholds, got {type(thresholds).__name__}")
    if thresholds.n_out != filtered.shape[1]:
        raise ValueError(
            f"thresholds have {thresholds.n_out} channels but the filtered residuals have "
            f"{filtered.shape[1]} (shape {filtered.shape}); one band per residual channel"
        )
    return filtered


class Detection(eqx.Module):
    """The detector's output for one scenario.

    **Fields:**

    - `alarm`: shape `(N,)`, True where any channel is flagged.
    - `flags`: shape `(N, n_out)`, True where a channel has been outside its band for at
      least `n_consecutive` consecutive samples ending at this one.
    - `outside`: shape `(N, n_out)`, True where a channel is outside its band (N = 1 flags).
    """

    alarm: Bool[Array, " n"]
    flags: Bool[Array, "n n_out"]
    outside: Bool[Array, "n n_out"]


def detect(filtered: ArrayLike, thresholds: Thresholds, n_consecutive: int = 1) -> Detection:
    """Detection: any filtered residual outside its band for `n_consecutive` samples.

    **Arguments:**

    - `filtered`: filtered residuals e_f, shape `(N, n_out)` (or `(N,)` for one channel,
      e.g. ε of eq. 17 against a one-channel band).
    - `thresholds`: a `Thresholds` with `n_out` bands.
    - `n_consecutive`: N >= 1; 1 is the plain rule (alarm on every outside sample).

    **Returns:**

    A `Detection`. Works under `jit` and `vmap` (thresholds broadcast or batched).

    **Raises:**

    `ValueError` if the threshold shape does not match the residual channels, or
    `n_consecutive` is not an integer >= 1.
    """
    e_f = _check_channels(_as_float(filtered), thresholds)
    conc = _concrete(n_consecutive)
    if conc is not None and (
        conc.ndim != 0 or not np.issubdtype(conc.dtype, np.integer) or conc < 1
    ):
        raise ValueError(f"n_consecutive must be an integer >= 1, got {n_consecutive!r}")
    outside = (e_f < thresholds.lower) | (e_f > thresholds.upper)

    def step(run, out_k):
        # Length of the current run of outside samples, per channel.
        run = jnp.where(out_k, run + 1, 0)
        return run, run

    _, runs = jax.lax.scan(step, jnp.zeros(e_f.shape[1], jnp.int32), outside)
    flags = runs >= n_consecutive
    return Detection(alarm=jnp.any(flags, axis=1), flags=flags, outside=outside)


def band_exceedance(filtered: ArrayLike, thresholds: Thresholds) -> Float[Array, " n"]:
    """A scalar detection score: how far outside its band the worst channel is.

    s(k) = max_c |e_f,c(k) - m_c| / h_c with m the band centre and h its half-width, so
    s(k) > 1 exactly where the plain (N = 1) detector alarms, and s(k) > α where it would
    alarm with every band scaled by α about its centre. Sweeping α gives the ROC of the
    band detector (`roc_curve(band_exceedance(...), labels, alphas)`).

    **Arguments:**

    - `filtered`: filtered residuals, shape `(N, n_out)` (or `(N,)`).
    - `thresholds`: a `Thresholds` with `n_out` bands.

    **Returns:**

    s, shape `(N,)`, non-negative.
    """
    e_f = _check_channels(_as_float(filtered), thresholds)
    centre = 0.5 * (thresholds.lower + thresholds.upper)
    half = 0.5 * (thresholds.upper - thresholds.lower)
    return jnp.max(jnp.abs(e_f - centre) / half, axis=1)


def consecutive_score(filtered: Float[Array, "N c"], lower, upper,
                      n_consecutive: int) -> Float[Array, " N"]:
    """The score of the band detector with the N-consecutive rule: per channel the band
    exceedance |e_f − m|/h (as in `band_exceedance`) held for `n_consecutive` samples
    (running minimum; −inf before a run can complete), then the worst channel. Its alarm
    `score > α` is exactly `detect`'s with every band scaled by α about its centre, so
    sweeping α gives the ROC (`fdi._sweep`) and fixes a FAR budget (`fdi._diagnosis._design`). For
    `n_consecutive = 1` it is `band_exceedance` itself."""
    centre = 0.5 * (lower + upper)
    half = 0.5 * (upper - lower)
    s = jnp.abs(filtered - centre) / half  # (N, c)
    held = s
    for j in range(1, int(n_consecutive)):  # static, small (the detector's N)
        shifted = jnp.concatenate([jnp.full((j, s.shape[1]), -jnp.inf, s.dtype), s[:-j]])
        held = jnp.minimum(held, shifted)
    return jnp.max(held, axis=1)
