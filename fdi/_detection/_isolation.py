"""Isolation: the decision rule of `docs/scoring.md` applied to the classifier's outputs.

The classifier (paper section 5.1) maps the modelling errors to one output per fault class
(`FAULT_CLASSES` order, `no_fault` first). Its outputs are filtered with the same eq. 16
filter as the residuals; at each sample the decision is the class with the largest filtered
output if that output is over the isolation threshold (the paper: 0.1) and the detector
alarms, else `no_fault` (0). If `no_fault` itself has the largest output the decision is
`no_fault` too.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._checks import as_float as _as_float
from .._checks import check_range as _check_range
from ._residuals import low_pass_filter

PAPER_ISOLATION_THRESHOLD: float = 0.1


class Isolation(eqx.Module):
    """The isolation decision of one scenario.

    **Fields:**

    - `decision`: shape `(N,)`, the decided class index per sample (0 = `no_fault`).
    - `filtered`: shape `(N, n_classes)`, the filtered classifier outputs (paper
      Figs. 32-37).
    """

    decision: Int[Array, " n"]
    filtered: Float[Array, "n n_classes"]


def isolate(
    outputs: ArrayLike,
    alarm: ArrayLike,
    *,
    mu: ArrayLike,
    threshold: ArrayLike = PAPER_ISOLATION_THRESHOLD,
    init: ArrayLike | None = None,
) -> Isolation:
    """Per-sample isolation decisions from classifier outputs and the detector's alarm.

    **Arguments:**

    - `outputs`: raw classifier outputs, shape `(N, n_classes)`, `no_fault` first.
    - `alarm`: the detector's per-sample alarm, shape `(N,)`.
    - `mu`: the eq. 16 filter constant in [0, 1) (use the residual filter's).
    - `threshold`: the isolation threshold, in (0, 1); default the paper's 0.1.
    - `init`: the filter state before the first sample (default 0).

    **Returns:**

    An `Isolation`. Works under `jit` and `vmap`.

    **Raises:**

    `ValueError` for an isolation threshold outside (0, 1), μ outside [0, 1), or shapes that
    do not match.
    """
    outputs = _as_float(outputs)
    alarm = jnp.asarray(alarm)
    if outputs.ndim != 2 or outputs.shape[1] < 2:
        raise ValueError(
            f"outputs must have shape (samples, classes) with at least 2 classes, got "
            f"{outputs.shape}"
        )
    if alarm.shape != outputs.shape[:1]:
        raise ValueError(
            f"alarm must have shape ({outputs.shape[0]},) to match outputs {outputs.shape}, "
            f"got {alarm.shape}"
        )
    threshold = _check_range(
        "isolation threshold", threshold, 0.0, 1.0, low_closed=False, high_closed=False
    )
    filtered = low_pass_filter(outputs, mu, init)
    best = jnp.argmax(filtered, axis=1)
    top = jnp.max(filtered, axis=1)
    decision = jnp.where(alarm.astype(bool) & (top > threshold), best, 0)
    return Isolation(decision=decision.astype(jnp.int32), filtered=filtered)


def decision_from_filtered(
    filtered: ArrayLike, alarm: ArrayLike, threshold: ArrayLike = PAPER_ISOLATION_THRESHOLD
) -> Int[Array, " n"]:
    """The decision rule alone, on outputs that are already filtered (e.g. a threshold sweep).

    **Arguments:**

    - `filtered`: filtered classifier outputs, shape `(N, n_classes)`.
    - `alarm`: shape `(N,)`.
    - `threshold`: in (0, 1).

    **Returns:**

    The decision, shape `(N,)`, as in `isolate`.
    """
    return isolate(filtered, alarm, mu=0.0, threshold=threshold).decision
