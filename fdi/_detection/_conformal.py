"""Detection bands with stated false-alarm bounds (run-level split conformal).

The detector alarms at sample k when some channel has been outside its band for the last N
samples (`fdi.detect`). With every band scaled by α about its centre, that alarm is exactly
s(k) > α for the held band score s of `consecutive_score` (the N-consecutive rule is part
of the score, so it is part of the design). The band *shape* (per-channel centre and
half-width) comes from one fault-free set (e.g. `thresholds_from_fault_free`); the common
scale α is then chosen on n *other* fault-free runs, the calibration runs.

**Setting.** The n calibration runs and a new run are exchangeable: independent seeds of
the same closed loop (same engine, ECU, noise model and schedule generator), each started
the same way and scored on m samples after a W-sample warm-up (W + m = the run length L).
Any dependence between the samples of one run is allowed. The design fixes in advance a
count c_max (the most calibration scores allowed above α) and takes α as the
(c_max + 1)-th largest of the n·m calibration scores.

**Per-sample bound.** For a new run of exactly m scored samples,

    E[FAR_new] <= (c_max/m + 1) / (n + 1)     (c_max the design's fixed count).

Proof sketch: let a* be the smallest level with at most c_max + m scores above it among
all (n+1)·m scores. Then a* <= α (α leaves at most c_max calibration scores above it, the
new run adding at most m), so the new run's alarms at α are at most its alarms at a*; a*
is a symmetric function of the n + 1 runs (c_max does not depend on the data), so by
exchangeability the new run holds on average 1/(n+1) of the at most c_max + m scores above
a*: E[count] <= (c_max + m)/(n + 1). (The realised count c <= c_max, reported as p̂, does
not enter: a bound written with it would not be symmetric.) A target t needs
n >= (1 - t)/t runs (999 at 1e-3).

**Per-run bound.** With c_max = 0 the bands are the calibration maximum: α = the largest
run maximum of the n runs, and a new run alarms iff its own maximum exceeds all n others,
so P(any false alarm in the new run) <= 1/(n + 1). The score is causal (sample k uses
samples <= k only), so the same holds for every *prefix* of a run: the statement covers
fault-free runs of any length up to L samples (`BandCalibration.covers`), started as the
calibration runs were. It does not cover longer runs (their later samples were never
calibrated), other engines or plants than the calibration closed loop, or sequences
with faults.

Both bounds are marginal (on average over calibration set and new run), not conditional on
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
    - `design_count`: c_max, the most calibration scores the design allows above α
      (fixed before the data are seen).
    - `design_far`: p̂, the realised pooled per-sample FAR of the calibration runs at α
      (<= c_max/(n·m); reported, not used by the bound).
    - `bound`: (c_max/m + 1)/(n + 1) >= E[FAR] of a new run of m scored samples (module
      docstring); <= `target`.
    - `run_bound`: 1/(n + 1) >= P(any false alarm in a new run of at most `run_length`
      samples) when c_max = 0 (the bands are the calibration maximum), else `None`.
    - `n_runs`, `n_scored`: n, and m (scored samples per run).
    - `warmup`: W, the samples at the start of each run that are not scored.
    - `n_consecutive`: the N of the detector the bound holds for.
    """

    thresholds: Thresholds
    base: Thresholds
    scale: float = eqx.field(static=True)
    target: float = eqx.field(static=True)
    design_count: int = eqx.field(static=True)
    design_far: float = eqx.field(static=True)
    bound: float = eqx.field(static=True)
    run_bound: float | None = eqx.field(static=True)
    n_runs: int = eqx.field(static=True)
    n_scored: int = eqx.field(static=True)
    warmup: int = eqx.field(static=True)
    n_consecutive: int = eqx.field(static=True)

    @property
    def run_length(self) -> int:
        """L = W + m, the run length in samples (from the run's first sample) the
        calibration runs had: the longest run the statements cover."""
        return self.warmup + self.n_scored

    def covers(self, n_samples: int) -> bool:
        """Whether the per-run statement covers a fault-free run of `n_samples` samples
        (from its first sample, warm-up included): c_max = 0 and W < n_samples <= L."""
        return self.run_bound is not None and self.warmup < int(n_samples) <= self.run_length

    def statement(self, n_samples: int | None = None, dt: float | None = None) -> dict:
        """What the bounds say, as a JSON-ready dict; with `n_samples`, whether they cover
        a run of that length (and `dt` [s] to state lengths in seconds too)."""
        L = self.run_length
        out = {"per_run_bound": self.run_bound,
               "per_run": (f"P(any false alarm in a fault-free run of at most {L} samples, "
                           f"scored after {self.warmup}) <= 1/(n+1) = {self.run_bound:.3g}"
                           if self.run_bound is not None else
                           "none (the bands are not the calibration maximum)"),
               "per_sample_bound": self.bound,
               "per_sample": (f"E[per-sample FAR of a fault-free run of exactly {L} samples] "
                              f"<= (c_max/m + 1)/(n+1) = {self.bound:.3g} with c_max = "
                              f"{self.design_count}, m = {self.n_scored}, n = {self.n_runs}"),
               "covered_run_samples": [self.warmup + 1, L],
               "assumes": "the calibration closed loop (engine, ECU, noise model, schedule "
                          "generator, start), independent seeds, no fault; marginal over "
                          "calibration set and run"}
        if dt is not None:
            out["covered_run_s"] = [(self.warmup + 1) * float(dt), L * float(dt)]
        if n_samples is not None:
            n_samples = int(n_samples)
            out["n_samples"] = n_samples
            out["covered"] = self.covers(n_samples)
            if not out["covered"]:
                out["why_not"] = (
                    f"the run has {n_samples} samples; the statements cover "
                    f"{self.warmup + 1}..{L}" if self.run_bound is not None else
                    "the bands are not the calibration maximum: no per-run statement")
        return out

    def summary(self) -> dict:
        """A JSON-ready dict of the numbers and the statement of the bound."""
        return {"scale": self.scale, "target_far": self.target,
                "design_count": self.design_count, "design_far": self.design_far,
                "bound": self.bound, "run_bound": self.run_bound,
                "n_calibration_runs": self.n_runs, "n_scored_per_run": self.n_scored,
                "warmup": self.warmup, "run_length_samples": self.run_length,
                "n_consecutive": self.n_consecutive,
                "statement": self.statement()}


def scale_thresholds(base: Thresholds, scale: float) -> Thresholds:
    """`base` with every band scaled by `scale` (> 0) about its centre."""
    _check_range("scale", scale, 0.0, np.inf, low_closed=False, high_closed=False)
    centre = 0.5 * (base.lower + base.upper)
    half = 0.5 * (base.upper - base.lower)
    return Thresholds(lower=centre - scale * half, upper=centre + scale * half)


def _checked_runs(base: Thresholds, filtered, n_consecutive, warmup) -> np.ndarray:
    """`filtered` as a float array `(n_runs, N, n_out)`, after checking it, the detector's
    N and the warm-up against it."""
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
    return r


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
    per_run: bool = False,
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
    - `per_run`: take the bands at the calibration maximum (c_max = 0) whatever the target
      allows, so that the per-run statement holds (`run_bound` = 1/(n + 1)).

    **Returns:**

    A `BandCalibration`: the narrowest scale whose per-sample bound, with the design's
    fixed count c_max = floor((t·(n + 1) − 1)·m), is <= `target` (c_max = 0, the
    calibration maximum, whenever n·t < 1 + 1/m, e.g. n = 1000 at t = 1e-3).

    **Raises:**

    `ValueError` for a target outside (0, 1), too few runs (n < (1 - t)/t), a bad shape or
    warm-up, or non-finite residuals.
    """
    target = float(_check_range("target", target, 0.0, 1.0, low_closed=False,
                                high_closed=False))
    r = _checked_runs(base, filtered, n_consecutive, warmup)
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
    c_max = 0 if per_run else min(max(c_max, 0), s.size - 1)
    alpha = float(s[c_max])  # scores strictly above it: at most c_max (ties stay below)
    if not alpha > 0:
        raise ValueError("the calibration scores are not positive; the base bands do not fit "
                         "these residuals")
    c = int(np.sum(s > alpha))
    p_hat = c / (n * m)
    bound = (c_max / m + 1.0) / (n + 1.0)  # the fixed design count, not the realised c
    run_bound = 1.0 / (n + 1.0) if c_max == 0 else None
    return BandCalibration(thresholds=scale_thresholds(base, alpha), base=base, scale=alpha,
                           target=target, design_count=c_max, design_far=p_hat, bound=bound,
                           run_bound=run_bound, n_runs=n, n_scored=m, warmup=int(warmup),
                           n_consecutive=int(n_consecutive))


def widen_to_run_maxima(base: Thresholds, filtered: ArrayLike, *, n_consecutive: int = 1,
                        warmup: int = 0) -> Thresholds:
    """A band shape for the per-run statement: each channel's band of `base` scaled about
    its centre by that channel's largest held exceedance over fault-free runs.

    The conformal scale (`conformal_bands` with `per_run=True`) multiplies every band by one
    factor, the largest run maximum of the worst channel. When one channel's fault-free
    residual has heavier tails than the others (a model error that spikes on some
    transients), a quantile shape lets that channel set the factor for all of them, and the
    others lose sensitivity. Scaling each channel to its own run maxima first makes the
    channels comparable at the run level, so the common factor is near 1 on every channel.
    The runs must be other fault-free runs than the calibration runs (the statement needs
    the shape chosen without them), of the same length and start.

    **Arguments:**

    - `base`: the band shape to widen (e.g. `thresholds_from_fault_free`).
    - `filtered`: fault-free filtered residuals, `(n_runs, N, n_out)`.
    - `n_consecutive`: the detector's N (>= 1); the exceedance is held over N samples.
    - `warmup`: samples at the start of each run that are not used (0 <= W < N).

    **Returns:** a `Thresholds` with `base`'s centres; channel c's half-width is base's times
    max over runs and samples k >= W of channel c's held exceedance (`consecutive_score` of
    that channel alone).

    **Raises:** `ValueError` for a bad shape, `n_consecutive` or `warmup`, non-finite
    residuals, or a channel whose run maxima are not positive.
    """
    r = _checked_runs(base, filtered, n_consecutive, warmup)
    lo, hi = jnp.asarray(base.lower), jnp.asarray(base.upper)

    # each channel alone: vmapped over channels (its column and band), then over runs
    one = lambda e, lo_c, hi_c: consecutive_score(e[:, None], lo_c[None], hi_c[None],
                                                  int(n_consecutive))
    per_run = jax.vmap(jax.vmap(one, in_axes=(1, 0, 0)), in_axes=(0, None, None))
    scores = per_run(jnp.asarray(r), lo, hi)  # (runs, channels, N)
    factors = np.asarray(jnp.max(scores[:, :, int(warmup):], axis=(0, 2)), dtype=float)
    if not np.all(factors > 0):
        raise ValueError(f"the run maxima of channels {np.flatnonzero(~(factors > 0)).tolist()} "
                         "are not positive; the base bands do not fit these residuals")
    centre = 0.5 * (base.lower + base.upper)
    half = 0.5 * (base.upper - base.lower) * jnp.asarray(factors, dtype=base.lower.dtype)
    return Thresholds(lower=centre - half, upper=centre + half)
