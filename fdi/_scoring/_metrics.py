"""Scoring: the metrics of `docs/scoring.md`, per scenario, jit- and vmap-able.

This module: detection rates, isolation (confusion, accuracy) and the one-scenario bundle
`scenario_metrics`; beside it `_masks` (input checks, warm-up and grace masks), `_events`
(fault events and their metrics), `_roc` (ROC, AUC, minimum detectable fault) and
`_summary` (the JSON-ready summary).

Protocol (how the words of docs/scoring.md are made exact here):

- A scenario has samples k = 0..N-1 at period dt, a per-sample alarm a(k) and true labels
  l(k) in `FAULT_CLASSES` order (0 = `no_fault`). A *faulty* sample has l(k) != 0.
- *Events* are the maximal runs of a constant non-zero label: [k_on, k_off). Two different
  faults back to back are two events.
- *Warm-up* W: samples k < W are not scored at all. Their alarms and decisions are ignored
  (treated as 0 / `no_fault`), they count in no rate, no confusion matrix and no accuracy.
  An event that starts in the warm-up is still an event; its alarms before W do not count
  and its delays are still measured from its k_on. (Choose W below the first onset.)
- *Grace* G: the fault-free samples k_off <= k < k_off + G after each event are not scored
  as fault-free (not in the FAR, not in the confusion matrix). Faulty samples are never in
  a grace window.
- The *detection window* of an event is [k_on, k_off + G), clipped at N and at the onset of
  the next event, so an alarm is credited to at most one event.
- TDR, FAR, per-class TDR, confusion matrix and isolation accuracy are per sample; they are
  NaN where their denominator is 0 (and None in `summarise_scenario`). Counts are returned
  as well so that sweeps can pool them (sum over scenarios, then divide).
- *Detected*: an (unignored) alarm in the detection window. *Detection delay*: (first such
  alarm - k_on)·dt, NaN if not detected.
- The isolation clauses of docs/scoring.md speak of "the window" and of "the window's end"; both
  are read as the *fault* window [k_on, k_off) (the grace window is left out: there the
  fault is over and the decision is expected to return to `no_fault`, which must not
  count against the isolation of the fault).
- *Isolated* (the rule of docs/scoring.md): with f the first (unignored) alarm in the fault
  window, more than half of the samples f..k_off-1 are decided as the true class (every
  sample counts, alarmed or not; an event without an alarm in its fault window is not
  isolated).
- *Isolated, plurality rule* (the older, looser one, `isolated_plurality`): over the alarmed
  samples of the fault window, the true class is the unique most frequent decision
  (`no_fault` decisions count as a class; a tie is not isolated).
- *Clear time*: with the grace window [k_off, window_stop) of an event, (c - k_off)·dt
  where c is one past the last alarm in it (c = k_off without alarms there); NaN when
  the alarm is still on at the window's last sample (not cleared within the grace) or
  the window is empty (grace 0, or the next fault starts at k_off).
- *Isolation delay*: (k* - k_on)·dt with k* the first sample from which the decision is the
  true class at every sample up to k_off - 1. NaN if the decision at k_off - 1 is not the
  true class. It is defined independently of *isolated*.
- ROC: the alarm is `score > threshold`; TDR and FAR as above at each threshold of a grid;
  AUC by the trapezoid rule over the points sorted by FAR with the end points (0, 0) and
  (1, 1) added; TDR at FAR = 1 % is the largest TDR among the grid points with FAR <= 1 %
  (no interpolation: an operating point that exists).
"""


import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int

from .._labels import N_CLASSES
from ._events import EventMetrics, _check_max_events, _check_scenario, _event_metrics
from ._masks import (
    _ANY_CLASS,
    DEFAULT_MAX_EVENTS,
    _check_labels,
    _check_per_sample,
    _protocol,
    _ratio,
    _scored,
)

# ---------------------------------------------------------------- detection rates


class DetectionCounts(eqx.Module):
    """Per-sample detection counts of one scenario (sum over scenarios to pool).

    **Fields:**

    - `n_faulty`: scored faulty samples; `n_detected`: those with an alarm.
    - `n_fault_free`: scored fault-free samples; `n_false_alarms`: those with an alarm.
    """

    n_faulty: Int[Array, ""]
    n_detected: Int[Array, ""]
    n_fault_free: Int[Array, ""]
    n_false_alarms: Int[Array, ""]

    @property
    def tdr(self) -> Float[Array, ""]:
        """True detection rate, NaN without scored faulty samples."""
        return _ratio(self.n_detected, self.n_faulty)

    @property
    def far(self) -> Float[Array, ""]:
        """False alarm rate, NaN without scored fault-free samples."""
        return _ratio(self.n_false_alarms, self.n_fault_free)


def _detection_counts(alarm, labels, warmup, grace):
    scored = _scored(labels, warmup, grace)
    faulty = scored & (labels != 0)
    free = scored & (labels == 0)
    return DetectionCounts(
        n_faulty=jnp.sum(faulty),
        n_detected=jnp.sum(faulty & alarm),
        n_fault_free=jnp.sum(free),
        n_false_alarms=jnp.sum(free & alarm),
    )


def detection_counts(
    alarm: ArrayLike, labels: ArrayLike, *, warmup: int = 0, grace: int = 0
) -> DetectionCounts:
    """The per-sample detection counts behind TDR and FAR.

    **Arguments:**

    - `alarm`: shape `(N,)`, the detector's alarm.
    - `labels`: true labels, shape `(N,)`.
    - `warmup`, `grace`: see the module docstring.

    **Returns:**

    A `DetectionCounts` (its `.tdr` and `.far` are the rates).
    """
    labels = _check_labels(labels, _ANY_CLASS)
    alarm = _check_per_sample("alarm", alarm, labels.shape[0]).astype(bool)
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_detection_counts)(alarm, labels, warmup, grace)


def detection_rates(
    alarm: ArrayLike, labels: ArrayLike, *, warmup: int = 0, grace: int = 0
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """True detection rate and false alarm rate, per sample (docs/scoring.md).

    **Arguments:**

    - `alarm`, `labels`: shape `(N,)`.
    - `warmup`, `grace`: see the module docstring.

    **Returns:**

    `(tdr, far)`, scalars; NaN where undefined.
    """
    c = detection_counts(alarm, labels, warmup=warmup, grace=grace)
    return c.tdr, c.far


def _per_class_tdr(alarm, labels, warmup, grace, n_classes):
    scored = _scored(labels, warmup, grace)
    onehot = jax.nn.one_hot(labels, n_classes, dtype=jnp.int32) * scored[:, None]
    n = jnp.sum(onehot, axis=0)
    hit = jnp.sum(onehot * alarm[:, None], axis=0)
    return _ratio(hit, n).at[0].set(jnp.nan)


def per_class_tdr(
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
    n_classes: int = N_CLASSES,
) -> Float[Array, " n_classes"]:
    """TDR per fault class: the alarmed fraction of the scored samples of each class.

    **Returns:**

    Shape `(n_classes,)`; entry 0 (`no_fault`) and absent classes are NaN.
    """
    labels = _check_labels(labels, n_classes)
    alarm = _check_per_sample("alarm", alarm, labels.shape[0]).astype(bool)
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_per_class_tdr)(alarm, labels, warmup, grace, n_classes)


# ---------------------------------------------------------------- isolation


def _confusion_counts(decision, labels, warmup, grace, n_classes):
    scored = _scored(labels, warmup, grace)
    d = jax.nn.one_hot(decision, n_classes, dtype=jnp.int32) * scored[:, None]
    t = jax.nn.one_hot(labels, n_classes, dtype=jnp.int32)
    return d.T @ t


def confusion_counts(
    decision: ArrayLike,
    labels: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
    n_classes: int = N_CLASSES,
) -> Int[Array, "n_classes n_classes"]:
    """Counts[i, j] = number of scored samples with true class j decided as class i.

    Scored: faulty samples after the warm-up and fault-free samples outside the warm-up
    and the grace windows. Sum over scenarios, then `normalise_confusion`, to pool.
    """
    labels = _check_labels(labels, n_classes)
    decision = _check_labels(
        _check_per_sample("decision", decision, labels.shape[0]), n_classes, "decision"
    )
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_confusion_counts)(decision, labels, warmup, grace, n_classes)


def normalise_confusion(counts: ArrayLike) -> Float[Array, "n_classes n_classes"]:
    """Column-normalise confusion counts (columns = true class sum to 1; empty ones NaN)."""
    counts = jnp.asarray(counts)
    return _ratio(counts, jnp.sum(counts, axis=0, keepdims=True))


def confusion_matrix(
    decision: ArrayLike,
    labels: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
    n_classes: int = N_CLASSES,
) -> Float[Array, "n_classes n_classes"]:
    """C[i, j] = fraction of scored samples of true class j decided as class i (docs/scoring.md).

    **Arguments:**

    - `decision`: decided class per sample, shape `(N,)`.
    - `labels`: true class per sample, shape `(N,)`.
    - `warmup`, `grace`: see the module docstring.
    - `n_classes`: 7 for `FAULT_CLASSES` (`no_fault` first).

    **Returns:**

    Shape `(n_classes, n_classes)`; each column sums to 1; columns of classes without
    scored samples are NaN.
    """
    return normalise_confusion(
        confusion_counts(decision, labels, warmup=warmup, grace=grace, n_classes=n_classes)
    )


def _isolation_counts(decision, alarm, labels, warmup, grace):
    det = _scored(labels, warmup, grace) & (labels != 0) & alarm
    return jnp.sum(det & (decision == labels)), jnp.sum(det)


def isolation_counts(
    decision: ArrayLike,
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
) -> tuple[Int[Array, ""], Int[Array, ""]]:
    """`(correct, detected)`: scored faulty alarmed samples decided right, and all of them."""
    labels = _check_labels(labels, _ANY_CLASS)
    n = labels.shape[0]
    alarm = _check_per_sample("alarm", alarm, n).astype(bool)
    decision = _check_per_sample("decision", decision, n)
    warmup, grace = _protocol(warmup, grace)
    return eqx.filter_jit(_isolation_counts)(decision, alarm, labels, warmup, grace)


def isolation_accuracy(
    decision: ArrayLike,
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    warmup: int = 0,
    grace: int = 0,
) -> Float[Array, ""]:
    """Fraction of detected (alarmed, scored) faulty samples decided as their true class.

    **Returns:**

    A scalar; NaN if no faulty sample was detected.
    """
    correct, detected = isolation_counts(decision, alarm, labels, warmup=warmup, grace=grace)
    return _ratio(correct, detected)


# ---------------------------------------------------------------- one scenario, all metrics


class ScenarioMetrics(eqx.Module):
    """All per-scenario metrics (arrays; NaN where undefined). Pool sweeps via the counts.

    **Fields:**

    - `counts`: `DetectionCounts`; `tdr`, `far`: the per-sample rates.
    - `tdr_per_class`: shape `(n_classes,)`, NaN for `no_fault` and absent classes.
    - `events`: `EventMetrics`.
    - `confusion_counts`: `(n_classes, n_classes)` or None without decisions.
    - `confusion`: the column-normalised matrix, or None.
    - `isolation_correct`, `isolation_detected`: counts behind `isolation_accuracy`, or None.
    - `isolation_accuracy`: scalar or None.
    """

    counts: DetectionCounts
    tdr: Float[Array, ""]
    far: Float[Array, ""]
    tdr_per_class: Float[Array, " n_classes"]
    events: EventMetrics
    confusion_counts: Int[Array, "n_classes n_classes"] | None
    confusion: Float[Array, "n_classes n_classes"] | None
    isolation_correct: Int[Array, ""] | None
    isolation_detected: Int[Array, ""] | None
    isolation_accuracy: Float[Array, ""] | None


def _scenario_metrics(alarm, labels, dt, warmup, grace, decision, max_events, n_classes):
    counts = _detection_counts(alarm, labels, warmup, grace)
    ev = _event_metrics(alarm, labels, dt, warmup, grace, decision, max_events, n_classes)
    tdr_c = _per_class_tdr(alarm, labels, warmup, grace, n_classes)
    if decision is None:
        cc = conf = correct = det = acc = None
    else:
        cc = _confusion_counts(decision, labels, warmup, grace, n_classes)
        conf = normalise_confusion(cc)
        correct, det = _isolation_counts(decision, alarm, labels, warmup, grace)
        acc = _ratio(correct, det)
    return ScenarioMetrics(
        counts=counts,
        tdr=counts.tdr,
        far=counts.far,
        tdr_per_class=tdr_c,
        events=ev,
        confusion_counts=cc,
        confusion=conf,
        isolation_correct=correct,
        isolation_detected=det,
        isolation_accuracy=acc,
    )


def scenario_metrics(
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    dt: ArrayLike,
    warmup: int = 0,
    grace: int = 0,
    decision: ArrayLike | None = None,
    max_events: int = DEFAULT_MAX_EVENTS,
    n_classes: int = N_CLASSES,
) -> ScenarioMetrics:
    """Every metric of docs/scoring.md for one scenario, as arrays.

    For sweeps: `jax.vmap(functools.partial(scenario_metrics, dt=0.1, warmup=W, grace=G))`
    over `(alarm, labels, decision)` batches, under `jit` with `max_events` and `n_classes`
    static.

    **Arguments:**

    - `alarm`, `labels`: shape `(N,)`.
    - `dt`: sample period in seconds.
    - `warmup`, `grace`: see the module docstring.
    - `decision`: optional isolation decisions, shape `(N,)`.
    - `max_events`, `n_classes`: static sizes.

    **Returns:**

    A `ScenarioMetrics`.
    """
    _check_max_events(max_events)
    args = _check_scenario(alarm, labels, dt, warmup, grace, decision, n_classes)
    return eqx.filter_jit(_scenario_metrics)(*args, max_events, n_classes)
