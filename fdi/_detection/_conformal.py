"""Detection bands with a stated false-alarm guarantee (run-level split conformal).

The detector alarms at sample k when some channel has been outside its band for the last N
samples (`fdi.detect`). With every band scaled by α about its centre, that alarm is exactly
s(k) > α for the held band score s of `consecutive_score` (the N-consecutive rule is part
of the score, so it is part of the design). The band *shape* (per-channel centre and
half-width) comes from one fault-free set (e.g. `thresholds_from_fault_free`); the common
scale α is then chosen on n *other* fault-free runs, the calibration runs.

**The bound.** Let the n calibration runs and a new run be exchangeable (independent seeds
of the same closed loop, each with m scored samples after the warm-up; any dependence
between the samples of one run is allowed). Let p̂(α) be the pooled fraction of the n·m
calibration scores above α. Then, for the α chosen here, the expected per-sample
false-alarm rate of the new run obeys

    E[FAR_new] <= (n·p̂ + 1) / (n + 1).

Proof sketch: let a* be the smallest level with at most c + m scores above it among all
(n+1)·m scores, c = n·m·p̂ the calibration count above α. Then a* <= α (α itself leaves at
most c + m above it, the new run adding at most m), so the new run's alarms at α are at most
its alarms at a*; a* is a symmetric function of the n + 1 runs, so by exchangeability the
new run holds on average 1/(n+1) of the at most c + m scores above a*: E[count] <= (c +
m)/(n + 1), i.e. the bound above. The price of allowing arbitrary dependence inside a run is
the "+1": a target t needs n >= (1 - t)/t runs (999 at 1e-3), which the batched closed-loop
kernel makes cheap (short runs suffice; the new run must have the same length m).
The guarantee is marginal (on average over calibration and new run), not conditional on
the calibration set; the FAR on fresh runs must still be measured and reported.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from .._checks import check_range as _check_range
from ._thresholds import Thresholds, consecutive_score


class BandCalibration(eqx.Module):
    """The result of `conformal_bands` (all plain Python numbers but the bands).

    **Fields:**

    - `thresholds`: the calibrated bands (the base bands scaled by `scale` about their
      centres), in the residual's units.
    - `base`: the band shape that was scaled.
    - `scale`: α, dimensionless (1 = the base bands).
    - `target`: the per-sample false-alarm rate the bound is held to.
    - `design_far`: p̂, the pooled per-sample FAR of the calibration runs at α.
    - `bound`: (n·p̂ + 1)/(n + 1) >= E[FAR] of a new run (module docstring); <= `target`.
    - `n_runs`, `n_scored`: n, and m (scored samples per run).
    - `n_consecutive`: the N of the detector the bound holds for.
    """

    thresholds: Thresholds
    base: Thresholds
    scale: float = eqx.field(static=True)
    target: float = eqx.field(static=True)
    design_far: float = eqx.field(static=True)
    bound: float = eqx.field(static=True)
    n_runs: int = eqx.field(static=True)
    n_scored: int = eqx.field(static=True)
    n_consecutive: int = eqx.field(static=True)

    def summary(self) -> dict:
        """A JSON-ready dict of the numbers and the statement of the bound."""
        return {"scale": self.scale, "target_far": self.target, "design_far": self.design_far,
                "bound": self.bound, "n_calibration_runs": self.n_runs,
                "n_scored_per_run": self.n_scored, "n_consecutive": self.n_consecutive,
                "statement": "E[per-sample FAR of a new fault-free run of the same length] <= "
                             "(n*p_hat + 1)/(n + 1) for n exchangeable calibration runs "
                             "(run-level split conformal; any dependence within a run)"}


def scale_thresholds(base: Thresholds, scale: float) -> Thresholds:
    """`base` with every band scaled by `scale` (> 0) about its centre."""
    _check_range("scale", scale, 0.0, np.inf, low_closed=False, high_closed=False)
    centre = 0.5 * (base.lower + base.upper)
    half = 0.5 * (base.upper - base.lower)
    return Thresholds(lower=centre - scale * half, upper=centre + scale * half)


def min_calibration_runs(target: float) -> int:
    """The fewest calibration runs for which `target` can be certified: n >= (1 - t)/t."""
    _check_range("target", target, 0.0, 1.0, low_closed=False, high_closed=False)
    return math.ceil((1.0 - target) / target - 1e-9)


def conformal_bands(
    base: Thresholds,
    filtered: ArrayLike,
    *,
    target: float = 1e-3,
    n_consecutive: int = 1,
    warmup: int = 0,
) -> BandCalibration:
    """Scale `base` so that the N-consecutive band detector meets a per-sample FAR target
    with the finite-sample bound of the module docstring.

    **Arguments:**

    - `base`: the band shape (chosen on other data than `filtered`).
    - `filtered`: fault-free filtered residuals of the calibration runs, shape
      `(n_runs, N, n_out)`, one independent seed per run.
    - `target`: t in (0, 1), the per-sample FAR the bound must not exceed.
    - `n_consecutive`: the detector's N (>= 1).
    - `warmup`: samples at the start of each run that are not scored (0 <= W < N).

    **Returns:**

    A `BandCalibration`: the largest-FAR (narrowest) scale whose bound is <= `target`.

    **Raises:**

    `ValueError` for a target outside (0, 1), too few runs (n < (1 - t)/t), a bad shape or
    warm-up, or non-finite residuals.
    """
    target = float(_check_range("target", target, 0.0, 1.0, low_closed=False,
                                high_closed=False))
    r = np.asarray(filtered, dtype=float)
    if r.ndim != 3 or r.shape[-1] != base.n_out:
        raise ValueError(f"filtered must have shape (n_runs, N, {base.n_out}), got {r.shape}")
    if not isinstance(n_consecutive, int | np.integer) or n_consecutive < 1:
        raise ValueError(f"n_consecutive must be an integer >= 1, got {n_consecutive!r}")
    if not isinstance(warmup, int | np.integer) or not 0 <= warmup < r.shape[1] - n_consecutive:
        raise ValueError(f"warmup must be an integer in [0, {r.shape[1] - n_consecutive}), "
                         f"got {warmup!r}")
    if not np.all(np.isfinite(r)):
        raise ValueError("filtered residuals must be finite")
    n, m = r.shape[0], r.shape[1] - int(warmup)
    need = min_calibration_runs(target)
    if n < need:
        raise ValueError(f"a per-sample FAR target of {target:g} needs at least {need} "
                         f"calibration runs (n >= (1 - t)/t), got {n}")
    score = jax.vmap(lambda e: consecutive_score(e, base.lower, base.upper,
                                                 int(n_consecutive)))(jnp.asarray(r))
    s = np.sort(np.asarray(score)[:, int(warmup):].ravel())[::-1]  # descending
    # the most calibration scores above α the bound allows: (c/m + 1)/(n + 1) <= t
    c_max = int(math.floor((target * (n + 1) - 1.0) * m + 1e-9))
    c_max = min(max(c_max, 0), s.size - 1)
    alpha = float(s[c_max])  # scores strictly above it: at most c_max (ties stay below)
    if not alpha > 0:
        raise ValueError("the calibration scores are not positive; the base bands do not fit "
                         "these residuals")
    c = int(np.sum(s > alpha))
    p_hat = c / (n * m)
    bound = (n * p_hat + 1.0) / (n + 1.0)
    return BandCalibration(thresholds=scale_thresholds(base, alpha), base=base, scale=alpha,
                           target=target, design_far=p_hat, bound=bound, n_runs=n, n_scored=m,
                           n_consecutive=int(n_consecutive))
