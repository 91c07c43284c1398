"""Fault events and their metrics: the maximal runs of a constant non-zero label, and per
event detection, delay, clear time, isolation (strict and plurality) and isolation
delay (the protocol of `fdi._scoring._metrics`)."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .._labels import N_CLASSES
from ._masks import (
    _ANY_CLASS,
    DEFAULT_MAX_EVENTS,
    _check_dt,
    _check_labels,
    _check_per_sample,
    _protocol,
)

# ---------------------------------------------------------------- events


class Events(eqx.Module):
    """The fault events of one scenario, padded to a fixed `max_events` (for jit/vmap).

    **Fields:**

    - `label`: the class of each event, shape `(max_events,)`; 0 in padding.
    - `start`: k_on (first faulty sample), shape `(max_events,)`; N in padding.
    - `stop`: k_off (one past the last faulty sample); N in padding.
    - `valid`: True for real events.
    - `count`: the number of real events.
    """

    label: Int[Array, " e"]
    start: Int[Array, " e"]
    stop: Int[Array, " e"]
    valid: Bool[Array, " e"]
    count: Int[Array, ""]


def _find_events(labels, max_events):
    n = labels.shape[0]
    k = jnp.arange(n)
    change = jnp.concatenate([jnp.ones((1,), bool), labels[1:] != labels[:-1]])
    is_start = change & (labels != 0)
    count = jnp.sum(is_start)
    (start,) = jnp.nonzero(is_start, size=max_events, fill_value=n)
    start = eqx.error_if(
        start,
        count > max_events,
        f"the labels have more fault events than max_events={max_events}; raise it",
    )
    # Next run boundary strictly after k (N if none): the stop of a run starting at k.
    next_change = jax.lax.cummin(jnp.where(change, k, n), reverse=True)
    next_change = jnp.concatenate([next_change, jnp.full((2,), n, next_change.dtype)])
    stop = next_change[start + 1]
    label = jnp.concatenate([labels, jnp.zeros((1,), labels.dtype)])[start]
    valid = jnp.arange(max_events) < count
    return Events(label=label, start=start, stop=stop, valid=valid, count=count)


def _check_max_events(max_events):
    if isinstance(max_events, bool) or not isinstance(max_events, int) or max_events < 1:
        raise ValueError(f"max_events must be a positive int, got {max_events!r}")


def find_events(labels: ArrayLike, *, max_events: int = DEFAULT_MAX_EVENTS) -> Events:
    """The maximal runs of a constant non-zero label.

    **Arguments:**

    - `labels`: true labels, shape `(N,)`.
    - `max_events`: static size of the padded result.

    **Returns:**

    An `Events`, in time order.

    **Raises:**

    `ValueError` if `max_events < 1`; at run time (`eqx.error_if`) if the scenario has more
    events than `max_events`.
    """
    labels = _check_labels(labels, _ANY_CLASS)
    _check_max_events(max_events)
    return eqx.filter_jit(_find_events)(labels, max_events)


class EventMetrics(eqx.Module):
    """Per-event detection and isolation results of one scenario (padded like `Events`).

    **Fields:**

    - `events`: the `Events`.
    - `window_stop`: end (exclusive) of each detection window [k_on, window_stop).
    - `detected`: shape `(max_events,)`; False in padding.
    - `detection_delay`: seconds, NaN if not detected or padding.
    - `isolated`: the rule of docs/scoring.md; False in padding or without decisions (see the
      module docstring).
    - `isolation_delay`: seconds, NaN if undefined, in padding or without decisions.
    - `isolated_plurality`: the older plurality rule (module docstring), labelled as such.
    - `clear_time`: seconds from k_off until the alarm clears in the grace window; NaN if
      it does not clear there, the window is empty, or padding.
    """

    events: Events
    window_stop: Int[Array, " e"]
    detected: Bool[Array, " e"]
    detection_delay: Float[Array, " e"]
    isolated: Bool[Array, " e"]
    isolation_delay: Float[Array, " e"]
    isolated_plurality: Bool[Array, " e"]
    clear_time: Float[Array, " e"]


def _event_metrics(alarm, labels, dt, warmup, grace, decision, max_events, n_classes):
    n = labels.shape[0]
    ev = _find_events(labels, max_events)
    k = jnp.arange(n)
    live = k >= warmup
    alarm = alarm & live
    # First faulty sample at or after k (N if none): clips a window at the next event.
    next_faulty = jax.lax.cummin(jnp.where(labels != 0, k, n), reverse=True)
    next_faulty = jnp.concatenate([next_faulty, jnp.full((1,), n, next_faulty.dtype)])
    window_stop = jnp.minimum(ev.stop + grace, next_faulty[ev.stop])
    window_stop = jnp.where(ev.valid, window_stop, n)
    in_window = (k[None, :] >= ev.start[:, None]) & (k[None, :] < window_stop[:, None])
    hits = in_window & alarm[None, :]
    detected = ev.valid & jnp.any(hits, axis=1)
    first = jnp.argmax(hits, axis=1)
    fdt = jnp.result_type(dt, float)
    detection_delay = jnp.where(detected, (first - ev.start).astype(fdt) * dt, jnp.nan)

    # clear time: one past the last alarm in the grace part [k_off, window_stop)
    in_grace = (k[None, :] >= ev.stop[:, None]) & (k[None, :] < window_stop[:, None])
    last_alarm = jnp.max(jnp.where(in_grace & alarm[None, :], k[None, :], ev.stop[:, None] - 1),
                         axis=1)
    cleared = ev.valid & (window_stop > ev.stop) & (last_alarm + 1 < window_stop)
    clear_time = jnp.where(cleared, (last_alarm + 1 - ev.stop).astype(fdt) * dt, jnp.nan)

    e = ev.start.shape[0]
    if decision is None:
        isolated = plurality = jnp.zeros((e,), bool)
        isolation_delay = jnp.full((e,), jnp.nan, fdt)
    else:
        decision = jnp.where(live, decision, 0)
        in_fault = (k[None, :] >= ev.start[:, None]) & (k[None, :] < ev.stop[:, None])
        # Decision histogram over the alarmed samples of each fault window, (events, classes).
        onehot = jax.nn.one_hot(decision, n_classes, dtype=fdt)
        counts = (in_fault & alarm[None, :]).astype(fdt) @ onehot
        true_count = jnp.take_along_axis(counts, ev.label[:, None], axis=1)[:, 0]
        others = jnp.where(jax.nn.one_hot(ev.label, n_classes, dtype=bool), -1.0, counts)
        plurality = ev.valid & (true_count > jnp.max(others, axis=1))
        # docs/scoring.md: > half of the samples from the first alarm to k_off decided right
        fault_hits = in_fault & alarm[None, :]
        any_hit = jnp.any(fault_hits, axis=1)
        f = jnp.argmax(fault_hits, axis=1)
        span = (k[None, :] >= f[:, None]) & in_fault
        right = jnp.sum(span & (decision[None, :] == ev.label[:, None]), axis=1)
        isolated = ev.valid & any_hit & (2 * right > jnp.sum(span, axis=1))
        wrong = in_fault & (decision[None, :] != ev.label[:, None])
        last_wrong = jnp.max(jnp.where(wrong, k[None, :], ev.start[:, None] - 1), axis=1)
        k_star = last_wrong + 1
        defined = ev.valid & (k_star < ev.stop)
        isolation_delay = jnp.where(defined, (k_star - ev.start).astype(fdt) * dt, jnp.nan)
    return EventMetrics(
        events=ev,
        window_stop=window_stop,
        detected=detected,
        detection_delay=detection_delay,
        isolated=isolated,
        isolation_delay=isolation_delay,
        isolated_plurality=plurality,
        clear_time=clear_time,
    )


def _check_scenario(alarm, labels, dt, warmup, grace, decision, n_classes):
    labels = _check_labels(labels, n_classes)
    n = labels.shape[0]
    alarm = _check_per_sample("alarm", alarm, n).astype(bool)
    dt = _check_dt(dt)
    warmup, grace = _protocol(warmup, grace)
    if decision is not None:
        decision = _check_labels(_check_per_sample("decision", decision, n), n_classes, "decision")
    return alarm, labels, dt, warmup, grace, decision


def event_metrics(
    alarm: ArrayLike,
    labels: ArrayLike,
    *,
    dt: ArrayLike,
    warmup: int = 0,
    grace: int = 0,
    decision: ArrayLike | None = None,
    max_events: int = DEFAULT_MAX_EVENTS,
    n_classes: int = N_CLASSES,
) -> EventMetrics:
    """Per event: detected, detection delay, isolated, isolation delay (docs/scoring.md).

    **Arguments:**

    - `alarm`: shape `(N,)`, the detector's alarm.
    - `labels`: true labels, shape `(N,)`.
    - `dt`: the sample period, seconds, > 0.
    - `warmup`, `grace`: see the module docstring.
    - `decision`: the isolation decision per sample, shape `(N,)`; None skips isolation
      (`isolated` all False, `isolation_delay` all NaN).
    - `max_events`: static bound on the number of events.
    - `n_classes`: the number of classes.

    **Returns:**

    An `EventMetrics`. Works under `jit` (`max_events`, `n_classes` static) and `vmap`.
    """
    _check_max_events(max_events)
    args = _check_scenario(alarm, labels, dt, warmup, grace, decision, n_classes)
    return eqx.filter_jit(_event_metrics)(*args, max_events, n_classes)
