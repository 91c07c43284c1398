"""Detector design on a validation sweep: the residual filter constant, the N-consecutive
rule and per-output bands chosen for the shortest detection delay at a false-alarm budget,
by exact ROC search or by gradient descent on a smooth surrogate; and a CUSUM detector
designed for the same budget.

Everything acts on *raw* residuals (the independent model's scaled errors, eq. 15) of a
set of validation scenarios with known labels, so a design never re-runs the engine or
the model: `DesignSet` holds them, `evaluate` scores any design on them with the metrics
of `fdi._scoring` (docs/scoring.md: per-sample FAR over scored fault-free samples, per-event
detection and delay), pooled over the scenarios.

**The budget is met exactly on the validation set.** For a fixed filter constant μ,
band shape and rule N, the alarm is `s_N(k) > α`, where s(k) = max_c |e_f,c(k) − m_c|/h_c
is the band exceedance (`band_exceedance`) and s_N the N-consecutive version of it
(`fdi._detection._thresholds.consecutive_score`, shared with the sweeps' ROC)
(per channel the minimum over its last N samples, then the maximum over channels: a
channel flagged after N consecutive samples outside, exactly as `detect` does). FAR(α)
is then a step function of α whose smallest admissible value
is an order statistic of s_N over the scored fault-free samples: no bisection, no
tolerance. Both designs end with this calibration, so "FAR ≤ target" holds on the
validation set by construction and must be checked, not assumed, on held-out data.

- `design_roc`: exhaustive search over a grid of μ and N; at each grid point the bands
  are the fault-free quantile bands (their shape per channel) scaled by the calibrated α;
  the point with the smallest *penalised mean delay* (an undetected event counts as its
  whole detection window) wins.
- `design_gradient`: per-channel band half-widths and μ by Optax on a smooth surrogate:
  soft per-channel outside indicators σ((|e_f − m| − h)/(τ h)), the soft N-consecutive
  rule, a soft alarm 1 − Π_c(1 − ·), the expected time to the first alarm of each event
  (the survival sum Σ_k Π_{j≤k}(1 − p_j), capped at the window like the penalised delay),
  with the bands' common scale calibrated to the budget inside the loss (a
  differentiable order statistic), so every step meets the budget exactly.
- `design_cusum`: two-sided CUSUM (`fdi.cusum`; reset "zero" by default, each crossing
  restarting its side, or "none") on the raw residuals,
  centred by the fault-free median and normalised by the fault-free spread per channel;
  a grid of drifts, the threshold calibrated like α.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._detection._cusum import cusum
from .._detection._residuals import low_pass_filter
from .._detection._thresholds import (
    Thresholds,
    consecutive_score,
    detect,
    thresholds_from_fault_free,
)
from .._scoring._events import _event_metrics
from .._scoring._masks import _scored
from .._scoring._metrics import _detection_counts

DESIGN_MAX_EVENTS = 4  # events per validation scenario (static size of the event tables)


class DesignSet(eqx.Module):
    """Raw residuals and labels of a set of validation (or held-out) scenarios.

    **Fields:**
    - `raw`: (S, N, c) raw residuals e = y − ŷ in the detector's units (scaled outputs).
    - `labels`: (S, N) true class per sample (0 = no fault).
    - `dt` [s], `warmup`, `grace` [samples]: the scoring protocol (docs/scoring.md).
    """

    raw: jax.Array
    labels: jax.Array
    dt: float = eqx.field(static=True)
    warmup: int = eqx.field(static=True)
    grace: int = eqx.field(static=True)

    def __check_init__(self):
        if self.raw.ndim != 3 or self.labels.shape != self.raw.shape[:2]:
            raise ValueError(f"raw must be (scenarios, samples, channels) and labels "
                             f"(scenarios, samples); got raw {self.raw.shape}, labels "
                             f"{self.labels.shape}")
        if not (self.dt > 0 and self.warmup >= 0 and self.grace >= 0):
            raise ValueError(f"need dt > 0, warmup >= 0, grace >= 0; got dt={self.dt}, "
                             f"warmup={self.warmup}, grace={self.grace}")
        if self.warmup >= self.raw.shape[1]:
            raise ValueError(f"warmup={self.warmup} leaves no scored samples of "
                             f"{self.raw.shape[1]}")

    @property
    def scored_fault_free(self):
        """(S, N) mask of the samples that count in the FAR."""
        sc = jax.vmap(lambda lab: _scored(lab, self.warmup, self.grace))(self.labels)
        return sc & (self.labels == 0)


def design_set(raw, labels, *, dt: float, warmup: int, grace: int) -> DesignSet:
    """A checked `DesignSet`: finite residuals, integer labels, at least one fault-free
    scored sample and one fault event."""
    raw = jnp.asarray(raw)
    labels = jnp.asarray(labels, jnp.int32)
    if not bool(jnp.all(jnp.isfinite(raw))):
        bad = np.flatnonzero(~np.all(np.isfinite(np.asarray(raw)), axis=(1, 2)))
        raise ValueError(f"raw residuals are not finite in scenarios {bad.tolist()[:10]}; "
                         "drop failed scenarios before designing")
    d = DesignSet(raw, labels, float(dt), int(warmup), int(grace))
    if not bool(jnp.any(d.scored_fault_free)):
        raise ValueError("the design set has no scored fault-free samples (FAR undefined)")
    if not bool(jnp.any(labels != 0)):
        raise ValueError("the design set has no faulty samples (delay undefined)")
    return d


# ------------------------------------------------------------------ designs


class BandDesign(eqx.Module):
    """A band detector: filter constant, per-output bands, N-consecutive rule."""

    mu: jax.Array
    thresholds: Thresholds
    n_consecutive: int = eqx.field(static=True)

    def alarm(self, raw):
        """(N,) alarm of one scenario's raw residuals (N, c)."""
        e_f = low_pass_filter(raw, self.mu)
        return detect(e_f, self.thresholds, self.n_consecutive).alarm


class CusumDesign(eqx.Module):
    """A CUSUM detector on centred raw residuals: r_c − bias_c, drift ν_c, threshold h_c
    (residual units), `reset` as in `fdi.cusum`; residuals in the warm-up are zeroed first
    so that the start-up transient does not charge the statistics."""

    bias: jax.Array
    drift: jax.Array
    threshold: jax.Array
    warmup: int = eqx.field(static=True)
    reset: str = eqx.field(default="zero", static=True)

    def statistic(self, raw):
        """(N,) max over channels and sides of g/threshold, and the (N,) alarm."""
        r = raw - self.bias
        r = jnp.where((jnp.arange(raw.shape[0]) >= self.warmup)[:, None], r, 0.0)
        c = cusum(r, drift=self.drift, threshold=self.threshold, reset=self.reset)
        return jnp.max(jnp.maximum(c.g_pos, c.g_neg) / self.threshold, axis=-1), c.alarm

    def alarm(self, raw):
        return self.statistic(raw)[1]


def evaluate_design(design, data: DesignSet) -> dict:
    """Pooled scores of `design` (a `BandDesign` or `CusumDesign`) on `data`.

    **Returns:** a dict of floats: `far` (pooled per-sample), `tdr`, `detected` (fraction
    of events), `mean_delay_s` and `p90_delay_s` (over detected events; None if none),
    `penalised_delay_s` (mean over events, an undetected event counting as its whole
    detection window), `n_events`, `n_false_alarms`, `n_fault_free`; and per fault class
    (`per_class`): detected fraction and mean delay."""
    return _score(_alarms(design, data.raw), data)


evaluate = evaluate_design  # the short name used in this module and its tests


@eqx.filter_jit
def _alarms(design, raw):
    return jax.vmap(design.alarm)(raw)


@eqx.filter_jit
def _metrics_batch(alarm, labels, dt, warmup, grace):
    counts = jax.vmap(lambda a, lab: _detection_counts(a, lab, warmup, grace))(alarm, labels)
    ev = jax.vmap(lambda a, lab: _event_metrics(a, lab, dt, warmup, grace, None,
                                                DESIGN_MAX_EVENTS, 7))(alarm, labels)
    return counts, ev


def _score(alarm, data: DesignSet) -> dict:
    counts, ev = _metrics_batch(alarm, data.labels, data.dt, data.warmup, data.grace)
    valid = np.asarray(ev.events.valid)
    det = np.asarray(ev.detected)[valid]
    delay = np.asarray(ev.detection_delay)[valid]
    window = (np.asarray(ev.window_stop) - np.asarray(ev.events.start))[valid] * data.dt
    cls = np.asarray(ev.events.label)[valid]
    nf, nfa = int(np.sum(counts.n_fault_free)), int(np.sum(counts.n_false_alarms))
    nq, nd = int(np.sum(counts.n_faulty)), int(np.sum(counts.n_detected))
    d = delay[det]
    per_class = {}
    for c in np.unique(cls):
        m = cls == c
        dc = delay[m & det]
        per_class[int(c)] = {"events": int(m.sum()), "detected": float(det[m].mean()),
                             "mean_delay_s": float(dc.mean()) if dc.size else None}
    return {
        "far": nfa / nf if nf else None, "tdr": nd / nq if nq else None,
        "detected": float(det.mean()) if det.size else None,
        "mean_delay_s": float(d.mean()) if d.size else None,
        "p90_delay_s": float(np.quantile(d, 0.9)) if d.size else None,
        "penalised_delay_s": float(np.where(det, delay, window).mean()) if det.size else None,
        "n_events": int(det.size), "n_false_alarms": nfa, "n_fault_free": nf,
        "per_class": per_class,
    }


# ------------------------------------------------------------------ calibration


def _calibrate(score, free_mask, target_far: float):
    """The smallest α with fraction(score > α over `free_mask`) ≤ target_far (exact)."""
    s = np.sort(np.asarray(score)[np.asarray(free_mask)])
    m = s.size
    allowed = math.floor(target_far * m)  # false alarms permitted
    if allowed >= m:
        return 0.0
    # `allowed` samples (fewer with ties) lie above it; the hair above the order statistic
    # keeps the band form (centre ± α·half, compared by `detect`) on the same side of it
    return float(s[m - 1 - allowed]) * (1.0 + 1e-9)


def _band_shape(data: DesignSet, mu, quantile: float):
    """Centre and half-width per channel of the fault-free quantile band at `mu`."""
    e_f = jax.vmap(lambda r: low_pass_filter(r, mu))(data.raw)
    th = thresholds_from_fault_free(e_f, quantile=quantile, margin=0.0,
                                    mask=data.scored_fault_free)
    return 0.5 * (th.lower + th.upper), 0.5 * (th.upper - th.lower)


def calibrate_bands(data: DesignSet, mu, centre, half, n_consecutive: int,
                    target_far: float) -> BandDesign:
    """Bands centre ± α·half with the α that meets `target_far` exactly on `data`."""
    _check_target(target_far)
    mu = jnp.asarray(mu, data.raw.dtype)
    score = _band_scores(data.raw, mu, centre, half, n_consecutive)
    alpha = max(_calibrate(score, data.scored_fault_free, target_far), 1e-12)
    th = Thresholds(centre - alpha * half, centre + alpha * half)
    return BandDesign(mu, th, n_consecutive)


@eqx.filter_jit
def _band_scores(raw, mu, centre, half, n: int):
    return jax.vmap(lambda r: consecutive_score(low_pass_filter(r, mu), centre - half,
                                                centre + half, n))(raw)


def _check_target(target_far):
    if not 0.0 <= target_far < 1.0:
        raise ValueError(f"target_far must be in [0, 1), got {target_far}")


# ------------------------------------------------------------------ ROC search


@dataclasses.dataclass
class SearchResult:
    design: object
    grid: list  # one dict per grid point: its parameters and validation scores


def design_roc(data: DesignSet, target_far: float, *,
               mus=(0.0, 0.5, 0.7, 0.8, 0.85, 0.9, 0.95),
               n_consecutive=(1, 2, 3), quantile: float = 0.999) -> SearchResult:
    """Exhaustive search over μ × N at the FAR budget; the smallest penalised mean delay
    on `data` wins (ties: smaller FAR)."""
    _check_target(target_far)
    for m in mus:
        if not 0.0 <= m < 1.0:
            raise ValueError(f"every mu must be in [0, 1), got {m}")
    grid, best = [], None
    for mu in mus:
        centre, half = _band_shape(data, mu, quantile)
        for n in n_consecutive:
            d = calibrate_bands(data, mu, centre, half, int(n), target_far)
            sc = evaluate(d, data)
            grid.append({"mu": float(mu), "n_consecutive": int(n), **_brief(sc)})
            key = (sc["penalised_delay_s"], sc["far"])
            if best is None or key < best[0]:
                best = (key, d)
    return SearchResult(best[1], grid)


def _brief(sc):
    return {k: sc[k] for k in ("far", "detected", "mean_delay_s", "penalised_delay_s")}


# ------------------------------------------------------------------ gradient design


def _allowed(data: DesignSet, target_far: float) -> int:
    return math.floor(target_far * int(jnp.sum(data.scored_fault_free)))


def _surrogate(theta, data: DesignSet, centre, half0, n: int, tau: float, allowed: int,
               objective: str = "delay"):
    """Smooth loss of the band design `theta`, its common scale calibrated inside the loss
    to the FAR budget (a differentiable order statistic, so the budget holds exactly at
    every step and only the shape of the bands and μ are free). `objective`: "delay",
    the expected penalised delay [s]; or "tdr", minus the soft per-sample TDR."""
    mu = jax.nn.sigmoid(theta["mu_logit"])
    rel = half0 * jnp.exp(theta["log_scale"] - jnp.mean(theta["log_scale"]))
    free = data.scored_fault_free
    e_f = jax.vmap(lambda r: low_pass_filter(r, mu))(data.raw)  # (S, N, c)
    s_c = jnp.abs(e_f - centre) / rel
    score = jax.vmap(lambda e: consecutive_score(e, centre - rel, centre + rel, n))(e_f)
    flat = jnp.sort(jnp.where(free, score, -jnp.inf).reshape(-1))
    alpha = flat[flat.shape[0] - 1 - allowed]

    def one(s_c, labels):
        log_out = jax.nn.log_sigmoid((s_c / alpha - 1.0) / tau)  # (N, c), 0 on the edge
        if n > 1:  # soft N-consecutive: product of the last n outside indicators
            log_out = sum(jnp.roll(log_out, i, axis=0) for i in range(n))
            log_out = jnp.where((jnp.arange(s_c.shape[0]) >= n - 1)[:, None], log_out,
                                -jnp.inf)
        # p(k) = 1 − Π_c (1 − o_c(k)), kept in logs: log(1 − p) = Σ_c log(1 − o_c)
        log_quiet = jnp.sum(jnp.log1p(-jnp.exp(jnp.minimum(log_out, -1e-12))), axis=-1)
        ev = _event_metrics(jnp.zeros_like(labels, bool), labels, data.dt, data.warmup,
                            data.grace, None, DESIGN_MAX_EVENTS, 7)
        k = jnp.arange(labels.shape[0])
        win = ((k[None, :] >= ev.events.start[:, None]) & (k[None, :] < ev.window_stop[:, None])
               & ev.events.valid[:, None] & (k[None, :] >= data.warmup))
        # expected samples before the first alarm of each event (capped at its window)
        survive = jnp.exp(jnp.cumsum(jnp.where(win, log_quiet[None, :], 0.0), axis=1))
        delay = jnp.sum(jnp.where(win, survive, 0.0), axis=1) * data.dt
        faulty = (labels != 0) & (k >= data.warmup)
        return (jnp.sum(jnp.where(ev.events.valid, delay, 0.0)), jnp.sum(ev.events.valid),
                jnp.sum(jnp.where(faulty, -jnp.expm1(log_quiet), 0.0)), jnp.sum(faulty))

    delay_sum, n_events, hits, n_faulty = jax.vmap(one)(s_c, data.labels)
    if objective == "tdr":
        return -jnp.sum(hits) / jnp.sum(n_faulty)
    return jnp.sum(delay_sum) / jnp.sum(n_events)


def design_gradient(data: DesignSet, target_far: float, *, init: BandDesign | None = None,
                    quantile: float = 0.999, steps: int = 300, learning_rate: float = 0.05,
                    tau: float = 0.1, optimizer=None, eval_every: int = 10,
                    objective: str = "delay", progress=None) -> SearchResult:
    """Per-channel band widths and μ by gradient descent on the smooth surrogate of the
    penalised mean delay, with the common scale of the bands calibrated to `target_far`
    inside the loss (`_surrogate`).

    **Arguments:** `init` (default: `design_roc`'s winner) fixes N and the start;
    `optimizer` any Optax optimizer (default Adam at `learning_rate`); `tau` the
    sigmoid's width relative to each band; `progress` an optional callable(step, loss).

    Every `eval_every` steps (and at the start) the current widths are calibrated to the
    budget and scored exactly on `data`; the best checkpoint by the exact objective
    (`objective="delay"`: penalised mean delay; `"tdr"`: per-sample TDR) is returned, so
    the result is never worse on `data` than its start (the surrogate's
    optimum and the exact metric's need not coincide).

    **Returns:** a `SearchResult` whose `grid` holds the optimisation trace (the surrogate
    and the exact loss: penalised delay in s, or −TDR)."""
    import optax

    _check_target(target_far)
    if objective not in ("delay", "tdr"):
        raise ValueError(f"objective must be 'delay' or 'tdr', got {objective!r}")
    if steps < 0 or tau <= 0 or eval_every < 1:
        raise ValueError(f"need steps >= 0, tau > 0, eval_every >= 1; got {steps}, {tau}, "
                         f"{eval_every}")
    if init is None:
        init = design_roc(data, target_far, quantile=quantile).design
    mu0 = float(np.clip(np.asarray(init.mu), 0.01, 0.99))
    n = init.n_consecutive
    centre = 0.5 * (init.thresholds.lower + init.thresholds.upper)
    half0 = 0.5 * (init.thresholds.upper - init.thresholds.lower)
    theta = {"mu_logit": jnp.asarray(math.log(mu0 / (1 - mu0)), data.raw.dtype),
             "log_scale": jnp.zeros_like(half0)}
    opt = optimizer or optax.adam(learning_rate)
    state = opt.init(theta)

    allowed = _allowed(data, target_far)

    @eqx.filter_jit
    def step(theta, state, data):
        loss, g = jax.value_and_grad(_surrogate)(theta, data, centre, half0, n, tau, allowed,
                                                 objective)
        upd, state = opt.update(g, state, theta)
        return optax.apply_updates(theta, upd), state, loss

    def checkpoint(theta):
        mu = jax.nn.sigmoid(theta["mu_logit"])
        d = calibrate_bands(data, mu, centre, half0 * jnp.exp(theta["log_scale"]), n,
                            target_far)
        sc = evaluate(d, data)
        return d, (sc["penalised_delay_s"] if objective == "delay" else -sc["tdr"])

    best = checkpoint(theta)
    trace = []
    for i in range(1, steps + 1):
        theta, state, loss = step(theta, state, data)
        if i % eval_every == 0 or i == steps:
            cand = checkpoint(theta)
            trace.append({"step": i, "surrogate_loss": float(loss), "exact_loss": cand[1]})
            if cand[1] < best[1]:
                best = cand
            if progress is not None:
                progress(i, float(loss))
    return SearchResult(best[0], trace)


# ------------------------------------------------------------------ CUSUM


def design_cusum(data: DesignSet, target_far: float, *,
                 drifts=(0.5, 1.0, 2.0, 4.0, 8.0), spread_quantile: float = 0.95,
                 reset: str = "zero") -> SearchResult:
    """CUSUM per channel on the raw residuals: bias = fault-free median, unit = the
    fault-free `spread_quantile` of |r − bias|; drift ν = κ·unit for κ in `drifts`; a
    common threshold h·unit calibrated to `target_far`; the smallest penalised delay wins.

    With `reset="none"` the statistic does not depend on h and h is the exact order
    statistic (as for the bands); but then the statistic a fault built up decays only at
    rate ν after it, and that tail, beyond the grace window, is charged as false alarms.
    With `reset="zero"` (default) each crossing restarts the side, and h is found by
    bisection on log h (FAR falls with h), to a relative 1e-6.
    """
    _check_target(target_far)
    if reset not in ("zero", "none"):
        raise ValueError(f"reset must be 'zero' or 'none', got {reset!r}")
    free = data.scored_fault_free
    r = np.asarray(data.raw)[np.asarray(free)]  # (M, c)
    bias = np.median(r, axis=0)
    unit = np.quantile(np.abs(r - bias), spread_quantile, axis=0)
    unit = np.where(unit > 0, unit, 1.0)
    dtype = data.raw.dtype
    bias_j, unit_j = jnp.asarray(bias, dtype), jnp.asarray(unit, dtype)
    allowed = _allowed(data, target_far)
    grid, best = [], None
    for kappa in drifts:
        if kappa < 0:
            raise ValueError(f"every drift must be >= 0, got {kappa}")
        make = lambda h, kappa=kappa: CusumDesign(bias_j, kappa * unit_j, h * unit_j,
                                                  data.warmup, reset)
        if reset == "none":
            score = _cusum_stats(make(jnp.asarray(1.0, dtype)), data.raw)
            h = max(_calibrate(score, free, target_far), 1e-12)
        else:
            lo, hi = -7.0, 9.0  # log10 h in units
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                n_fa = int(_cusum_false_alarms(make(jnp.asarray(10.0 ** mid, dtype)),
                                               data.raw, free))
                lo, hi = (mid, hi) if n_fa > allowed else (lo, mid)
                if hi - lo < 4e-7:
                    break
            h = 10.0 ** hi
        d = make(jnp.asarray(h, dtype))
        sc = evaluate(d, data)
        grid.append({"drift_units": float(kappa), "threshold_units": h, **_brief(sc)})
        key = (sc["penalised_delay_s"], sc["far"])
        if best is None or key < best[0]:
            best = (key, d)
    return SearchResult(best[1], grid)


@eqx.filter_jit
def _cusum_stats(design, raw):
    return jax.vmap(lambda r: design.statistic(r)[0])(raw)


@eqx.filter_jit
def _cusum_false_alarms(design, raw, free):
    return jnp.sum(jax.vmap(design.alarm)(raw) & free)
