"""The `unknown` answer: isolation that declines to name a class when none fits.

The classifier's filtered outputs (`Isolation.filtered`, `no_fault` first) say how well
each fault class fits the modelling errors. The *fit* of a sample is the largest filtered
output over the fault classes. While the detector alarms, a fit below a threshold τ means
that no trained fault looks like what is seen: the decision is then `UNKNOWN` instead of a
class. τ is calibrated on data with known, trained faults (the classifier's validation
runs): the `share` quantile of the fit over their alarmed faulty samples, so that about
that share of in-distribution decisions say `unknown`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

UNKNOWN: int = -1
"""The decision index of `unknown` (no class fits); class indices are 0..6."""


def class_fit(filtered: ArrayLike) -> Float[Array, "..."]:
    """The fit of each sample: the largest filtered classifier output over the fault
    classes (columns 1..), shape `filtered.shape[:-1]`."""
    f = jnp.asarray(filtered)
    if f.ndim < 1 or f.shape[-1] < 2:
        raise ValueError(f"filtered must have a last axis of >= 2 classes (no_fault first), "
                         f"got shape {f.shape}")
    return jnp.max(f[..., 1:], axis=-1)


def rejection_threshold(filtered: ArrayLike, alarm: ArrayLike, labels: ArrayLike, *,
                        share: float = 0.05) -> float:
    """τ: the `share` quantile of the fit over the samples that alarm and carry a fault.

    **Arguments:**
    - `filtered`: filtered classifier outputs, `(..., N, n_classes)`.
    - `alarm`: the detector's alarms, `(..., N)`.
    - `labels`: the true per-sample classes, `(..., N)` (0 = no fault).
    - `share`: in (0, 0.5): the share of those samples τ rejects.

    **Returns:** τ (a float); a `ValueError` when no sample alarms with a fault.
    """
    if not 0.0 < float(share) < 0.5:
        raise ValueError(f"share must be in (0, 0.5), got {share!r}")
    fit = np.asarray(class_fit(filtered))
    alarm, labels = np.asarray(alarm).astype(bool), np.asarray(labels)
    if alarm.shape != fit.shape or labels.shape != fit.shape:
        raise ValueError(f"alarm {alarm.shape} and labels {labels.shape} must have the "
                         f"shape of the fit {fit.shape} (filtered without its class axis)")
    sel = fit[alarm & (labels != 0)]
    if sel.size == 0:
        raise ValueError("no sample both alarms and carries a fault: nothing to calibrate on")
    return float(np.quantile(sel, share))


def reject_unknown(decision: ArrayLike, filtered: ArrayLike, alarm: ArrayLike,
                   threshold: float) -> Int[Array, "..."]:
    """The decisions with `UNKNOWN` where the detector alarms and the fit is below
    `threshold` (other samples keep their decision). Works under `jit` and `vmap`."""
    fit = class_fit(filtered)
    d = jnp.asarray(decision)
    if d.shape != fit.shape:
        raise ValueError(f"decision {d.shape} must have the shape of filtered without its "
                         f"class axis {fit.shape}")
    return jnp.where(jnp.asarray(alarm).astype(bool) & (fit < threshold), UNKNOWN,
                     d).astype(jnp.int32)
