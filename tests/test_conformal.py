"""The conformal band calibration: its bound, checked on held-out runs (never the design
runs), and its equivalence with the N-consecutive band detector."""

import functools

import jax
import numpy as np
import pytest

import fdi


def _runs(rng, n_runs, n=120, c=2):
    """Fault-free 'filtered residuals' with strong dependence inside a run: a per-run
    offset plus an AR(1) process (runs independent of each other)."""
    off = 0.5 * rng.standard_normal((n_runs, 1, c))
    e = np.empty((n_runs, n, c))
    x = rng.standard_normal((n_runs, c))
    for k in range(n):
        x = 0.9 * x + np.sqrt(1 - 0.81) * rng.standard_normal((n_runs, c))
        e[:, k] = x
    return e + off


BASE = fdi.Thresholds(lower=[-1.0, -2.0], upper=[1.0, 1.0])


@functools.lru_cache
def _alarm_fn(n_consecutive):
    return jax.jit(jax.vmap(lambda r, th: fdi.detect(r, th, n_consecutive).alarm,
                            in_axes=(0, None)))


def _alarms(e, th, n_consecutive):
    return np.asarray(_alarm_fn(n_consecutive)(e, th))


def test_min_runs_and_errors():
    assert fdi.min_calibration_runs(1e-3) == 999
    assert fdi.min_calibration_runs(0.02) == 49
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least 49 calibration runs"):
        fdi.conformal_bands(BASE, _runs(rng, 40), target=0.02)
    with pytest.raises(ValueError, match="target must be in"):
        fdi.conformal_bands(BASE, _runs(rng, 60), target=1.5)
    with pytest.raises(ValueError, match="shape"):
        fdi.conformal_bands(BASE, np.zeros((60, 10)), target=0.02)
    with pytest.raises(ValueError, match="warmup"):
        fdi.conformal_bands(BASE, _runs(rng, 60), target=0.02, warmup=200)


@pytest.mark.parametrize("n_consecutive", [1, 3])
def test_detector_at_the_scale_is_the_design_far(n_consecutive):
    rng = np.random.default_rng(1)
    e = _runs(rng, 80)
    cal = fdi.conformal_bands(BASE, e, target=0.05, n_consecutive=n_consecutive, warmup=10)
    alarm = _alarms(e, cal.thresholds, n_consecutive)
    # the detector with the calibrated bands alarms on exactly the design FAR
    assert alarm[:, 10:].mean() == pytest.approx(cal.design_far, abs=1e-12)
    # bound arithmetic with the design's fixed count c_max = floor((t (n + 1) - 1) m):
    # (c_max / m + 1) / (n + 1) <= target, whatever the realised count
    n, m = 80, 110
    c, c_max = round(cal.design_far * n * m), int(np.floor((0.05 * (n + 1) - 1) * m))
    assert cal.design_count == c_max
    assert cal.bound == pytest.approx((c_max / m + 1) / (n + 1))
    assert cal.bound <= 0.05
    # the narrowest bands allowed: c_max design exceedances (fewer only by ties of the
    # held score, which repeats values over N samples)
    assert c_max - 2 * n_consecutive <= c <= c_max
    # not the calibration maximum: no per-run statement
    assert cal.run_bound is None and not cal.covers(m + 10)
    # the bands are the base ones scaled about their centres
    np.testing.assert_allclose(np.asarray(cal.thresholds.upper - cal.thresholds.lower),
                               cal.scale * np.array([2.0, 3.0]))


def test_bound_holds_on_held_out_runs():
    # Calibrate on 400 runs for target 2 %, many times, and score fresh runs (never design
    # data). With n = 400 the bound's "+1" term is 1/401 = 0.0025, so the narrowest bands
    # allowed have a design FAR of ~0.0175 and the check has room to fail both ways: the
    # fresh FAR, averaged over calibrations (the guarantee is on average over calibration
    # and new run), stays under the target, and above half of it (slack under 2x); it
    # is near the calibration runs' own FAR (exchangeable runs).
    rng = np.random.default_rng(2)
    target, n_cal = 0.02, 400
    fresh = _runs(rng, 800)
    fars, bounds, design = [], [], []
    for _ in range(15):
        cal = fdi.conformal_bands(BASE, _runs(rng, n_cal), target=target, n_consecutive=2,
                                  warmup=10)
        a = _alarms(fresh, cal.thresholds, 2)
        fars.append(a[:, 10:].mean())
        bounds.append(cal.bound)
        design.append(cal.design_far)
    assert np.mean(bounds) <= target
    assert 0.5 * target < np.mean(fars) <= np.mean(bounds)
    assert np.mean(fars) >= 0.85 * np.mean(design)
    # and the plain quantile rule on pooled samples does not control it: same data, its
    # 98 % per-channel quantile bands give a FAR well over the target on fresh runs
    q = fdi.thresholds_from_fault_free(_runs(rng, 60)[:, 10:], quantile=0.99, margin=0.0)
    a = _alarms(fresh, q, 2)
    assert a[:, 10:].mean() > target


def test_per_run_statement_at_the_calibration_maximum():
    # n = 19 runs at t = 0.05 leave c_max = 0: the bands are the calibration maximum and
    # P(any false alarm in a new run of at most L samples) <= 1/(n + 1) = 0.05. Marginal
    # over calibration set and run: a fresh calibration set and a fresh run per trial.
    # The count over 400 trials must stay under the binomial 99.9 % point at the bound
    # (35 at p = 0.05), below the 40 a two-fold violation would give on average; runs are
    # scored as the detector scores them, also on a prefix (the statement covers it).
    from scipy.stats import binom

    rng = np.random.default_rng(3)
    n, trials, W = 19, 400, 10
    hits = hits_prefix = 0
    for _ in range(trials):
        cal = fdi.conformal_bands(BASE, _runs(rng, n), target=0.05, n_consecutive=2,
                                  warmup=W)
        assert cal.design_count == 0 and cal.run_bound == pytest.approx(1 / 20)
        a = _alarms(_runs(rng, 1), cal.thresholds, 2)[0]
        hits += bool(a[W:].any())
        hits_prefix += bool(a[W:60].any())
    limit = binom.ppf(0.999, trials, 1 / 20)
    assert limit < 2 * trials / 20
    assert hits <= limit and hits_prefix <= hits
    # exchangeable and continuous: the rate is 1/(n + 1) itself, not far below it
    assert hits >= binom.ppf(0.001, trials, 1 / 20)
    assert cal.run_length == 120 and cal.covers(120) and cal.covers(11)
    assert not cal.covers(121) and not cal.covers(10)
    st = cal.statement(500, dt=0.1)
    assert st["covered"] is False and "11..120" in st["why_not"]
    assert st["covered_run_s"] == pytest.approx([1.1, 12.0])


def test_per_run_takes_the_calibration_maximum():
    rng = np.random.default_rng(4)
    e = _runs(rng, 80)
    cal = fdi.conformal_bands(BASE, e, target=0.05, n_consecutive=3, warmup=10, per_run=True)
    assert cal.design_count == 0 and cal.design_far == 0.0
    assert cal.run_bound == pytest.approx(1 / 81) and cal.bound == pytest.approx(1 / 81)
    # the scale is the largest held score of the calibration runs: no run alarms at it
    score = np.max([np.asarray(fdi.consecutive_score(r, BASE.lower, BASE.upper, 3))[10:]
                    for r in e])
    assert cal.scale == pytest.approx(score)
    assert not _alarms(e, cal.thresholds, 3)[:, 10:].any()


def _held_max(e, lo, hi, n_consecutive, warmup):
    """Independent reference: per channel, the largest value that stays above itself for
    n_consecutive samples (a running minimum written as a loop), after the warm-up."""
    c, h = 0.5 * (lo + hi), 0.5 * (hi - lo)
    s = np.abs(e - c) / h
    best = -np.inf
    for k in range(warmup + n_consecutive - 1, s.shape[0]):
        if k - n_consecutive + 1 < 0:
            continue
        best = max(best, s[k - n_consecutive + 1:k + 1].min())
    return best


def test_widen_to_run_maxima_matches_a_loop_and_evens_out_the_channels():
    rng = np.random.default_rng(5)
    e = _runs(rng, 40)
    e[:, :, 0] *= 6.0  # one heavy channel: with the base shape it sets the common scale
    W, N = 10, 2
    wide = fdi.widen_to_run_maxima(BASE, e, n_consecutive=N, warmup=W)
    lo, hi = np.asarray(BASE.lower), np.asarray(BASE.upper)
    for ch in range(2):
        f = max(_held_max(r[:, ch], lo[ch], hi[ch], N, W) for r in e)
        assert np.asarray(wide.upper - wide.lower)[ch] == pytest.approx(f * (hi - lo)[ch],
                                                                         rel=1e-12)
    np.testing.assert_allclose(np.asarray(wide.lower + wide.upper), lo + hi, rtol=1e-12)
    # on fresh runs the common conformal scale is of order 1 on the widened shape, while on
    # the base shape the heavy channel sets it: the light channel's band ends up far wider
    cal = _runs(rng, 40)
    cal[:, :, 0] *= 6.0
    s_wide = fdi.conformal_bands(wide, cal, target=0.05, n_consecutive=N, warmup=W).scale
    s_base = fdi.conformal_bands(BASE, cal, target=0.05, n_consecutive=N, warmup=W).scale
    light_wide = s_wide * np.asarray(wide.upper - wide.lower)[1]
    light_base = s_base * (hi - lo)[1]
    assert 0.3 < s_wide < 2.0 and light_wide < 0.5 * light_base, (s_wide, s_base)
    with pytest.raises(ValueError, match="filtered must have shape"):
        fdi.widen_to_run_maxima(BASE, e[0], n_consecutive=N)
    with pytest.raises(ValueError, match="warmup"):
        fdi.widen_to_run_maxima(BASE, e, warmup=200)
