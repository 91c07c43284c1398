"""Detector design (fdi._diagnosis._design): exact FAR calibration, the N-consecutive score against
`detect`, the smooth surrogate against finite differences, CUSUM designs against
`fdi.cusum`, and a planted problem where the search must beat the fixed design."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
from fdi._diagnosis._design import (
    BandDesign,
    _calibrate,
    _surrogate,
    calibrate_bands,
    design_cusum,
    design_gradient,
    design_roc,
    design_set,
    evaluate,
)

DT, WARMUP, GRACE = 0.1, 20, 10
N, ONSET, STOP = 300, 150, 250


def _planted(seed=0, n_free=6, n_faulty=12, shift=0.02, sigma=0.004):
    """White-noise residuals on 3 channels; each faulty scenario adds a step `shift` on one
    channel over [ONSET, STOP) (sign and channel vary), label = channel + 1."""
    rng = np.random.default_rng(seed)
    raw = rng.normal(0.0, sigma, (n_free + n_faulty, N, 3))
    raw[:, :, 1] += 0.003  # a biased channel: bands must not be centred at 0
    labels = np.zeros((n_free + n_faulty, N), np.int32)
    for j in range(n_faulty):
        s, c = n_free + j, j % 3
        raw[s, ONSET:STOP, c] += shift * (1 if j % 2 else -1) * (1 + 0.5 * (j % 4))
        labels[s, ONSET:STOP] = c + 1
    return design_set(raw, labels, dt=DT, warmup=WARMUP, grace=GRACE)


def test_calibrate_is_the_exact_order_statistic():
    rng = np.random.default_rng(1)
    s = rng.normal(size=1000)
    mask = np.ones(1000, bool)
    for target in (0.0, 0.001, 0.01, 0.1):
        a = _calibrate(s, mask, target)
        assert np.mean(s > a) <= target
        # any smaller α (the next order statistic down) breaks the budget
        below = np.sort(s)[np.sort(s) < a / (1 + 1e-9)][-1]
        assert np.mean(s > below) > target


@pytest.mark.parametrize("n", [1, 2, 3])
def test_consecutive_score_matches_detect(n):
    rng = np.random.default_rng(2)
    e_f = jnp.asarray(rng.normal(size=(200, 3)))
    centre, half = jnp.asarray([0.1, -0.2, 0.0]), jnp.asarray([1.0, 0.7, 1.3])
    s = fdi._detection._thresholds.consecutive_score(e_f, centre - half, centre + half, n)
    for alpha in (0.5, 1.0, 1.7):
        th = fdi.Thresholds(centre - alpha * half, centre + alpha * half)
        ref = fdi.detect(e_f, th, n).alarm
        np.testing.assert_array_equal(np.asarray(s > alpha), np.asarray(ref))


def test_calibrated_bands_meet_the_budget_exactly():
    d = _planted()
    for n in (1, 3):
        design = calibrate_bands(d, 0.8, jnp.asarray([0.0, 0.003, 0.0]),
                                 jnp.asarray([0.01, 0.01, 0.01]), n, 0.002)
        sc = evaluate(design, d)
        assert sc["far"] <= 0.002
        # one notch tighter breaks it: the budget is used, not wasted
        tighter = BandDesign(design.mu, fdi.Thresholds(
            design.thresholds.lower * 0.999 + 0.001 * 0.5 * (design.thresholds.lower
                                                              + design.thresholds.upper),
            design.thresholds.upper * 0.999 + 0.001 * 0.5 * (design.thresholds.lower
                                                             + design.thresholds.upper)), n)
        assert evaluate(tighter, d)["n_false_alarms"] > sc["n_false_alarms"]


def test_evaluate_matches_metrics_per_scenario():
    d = _planted()
    design = BandDesign(jnp.asarray(0.9), fdi.Thresholds.symmetric(jnp.full(3, 0.01)), 3)
    sc = evaluate(design, d)
    delays, nfa, nf = [], 0, 0
    for raw, lab in zip(np.asarray(d.raw), np.asarray(d.labels)):
        alarm = design.alarm(jnp.asarray(raw))
        m = fdi.scenario_metrics(alarm, lab, dt=DT, warmup=WARMUP, grace=GRACE)
        nfa += int(m.counts.n_false_alarms)
        nf += int(m.counts.n_fault_free)
        ok = np.asarray(m.events.events.valid) & np.asarray(m.events.detected)
        delays += list(np.asarray(m.events.detection_delay)[ok])
    assert sc["n_false_alarms"] == nfa and sc["n_fault_free"] == nf
    assert sc["mean_delay_s"] == pytest.approx(np.mean(delays), rel=1e-12)


def test_roc_search_beats_the_fixed_design_on_held_out_data():
    val, test = _planted(seed=3), _planted(seed=4)
    fixed = BandDesign(jnp.asarray(0.9), fdi.thresholds_from_fault_free(
        jax.vmap(lambda r: fdi.low_pass_filter(r, 0.9))(val.raw), quantile=0.999,
        margin=0.1, mask=val.scored_fault_free), 3)
    f_val, f_test = evaluate(fixed, val), evaluate(fixed, test)
    res = design_roc(val, target_far=f_val["far"])
    o_val, o_test = evaluate(res.design, val), evaluate(res.design, test)
    assert o_val["far"] <= f_val["far"]
    assert o_val["penalised_delay_s"] < f_val["penalised_delay_s"]
    assert o_test["penalised_delay_s"] < f_test["penalised_delay_s"]
    assert len(res.grid) == 7 * 3


@pytest.mark.slow  # the surrogate's gradient compile and its differences
def test_surrogate_gradient_matches_finite_differences():
    d = _planted(n_free=2, n_faulty=3)
    centre, half = jnp.asarray([0.0, 0.003, 0.0]), jnp.asarray([0.012, 0.012, 0.012])
    theta = {"mu_logit": jnp.asarray(0.7), "log_scale": jnp.asarray([0.1, -0.2, 0.05])}
    for n, objective in ((2, "delay"), (1, "tdr")):
        f = jax.jit(lambda t: _surrogate(t, d, centre, half, n, 0.1, 2, objective))
        g = jax.grad(f)(theta)
        eps = 1e-6
        for name, idx in (("mu_logit", ()), ("log_scale", (1,))):
            tp = jax.tree.map(lambda x: x, theta)
            tm = jax.tree.map(lambda x: x, theta)
            tp[name] = tp[name].at[idx].add(eps)
            tm[name] = tm[name].at[idx].add(-eps)
            fd = (f(tp) - f(tm)) / (2 * eps)
            np.testing.assert_allclose(float(g[name][idx]), float(fd), rtol=1e-5, atol=1e-9)


def test_gradient_design_meets_budget_and_does_not_lose_to_its_start():
    d = _planted(seed=5)
    start = design_roc(d, 0.002, mus=(0.8,), n_consecutive=(2,)).design
    res = design_gradient(d, 0.002, init=start, steps=60, learning_rate=0.05)
    s0, s1 = evaluate(start, d), evaluate(res.design, d)
    assert s1["far"] <= 0.002
    assert s1["penalised_delay_s"] <= s0["penalised_delay_s"] + 1e-12
    assert res.grid[-1]["surrogate_loss"] < res.grid[0]["surrogate_loss"]
    # the TDR objective: raises the exact per-sample TDR at the same budget
    res_t = design_gradient(d, 0.002, init=start, steps=40, objective="tdr")
    s_t = evaluate(res_t.design, d)
    assert s_t["far"] <= 0.002 and s_t["tdr"] >= s0["tdr"]
    assert res_t.grid[-1]["surrogate_loss"] < res_t.grid[0]["surrogate_loss"]


@pytest.mark.parametrize("reset", ["zero", "none"])
def test_cusum_design_equals_fdi_cusum_and_meets_the_budget(reset):
    d = _planted(seed=6)
    res = design_cusum(d, 0.002, drifts=(0.5, 1.0), reset=reset)
    c = res.design
    sc = evaluate(c, d)
    assert sc["far"] <= 0.002
    if reset == "zero":  # with "none" the post-fault tail eats the budget (docstring)
        assert sc["detected"] == 1.0
    raw = np.asarray(d.raw[7])
    r = raw - np.asarray(c.bias)
    r[:WARMUP] = 0.0
    ref = fdi.cusum(r, drift=c.drift, threshold=c.threshold, reset=reset).alarm
    np.testing.assert_array_equal(np.asarray(c.alarm(jnp.asarray(raw))), np.asarray(ref))
    assert len(res.grid) == 2
    # the budget is used: a threshold 1 % lower breaks it
    lower = type(c)(c.bias, c.drift, c.threshold * 0.99, c.warmup, c.reset)
    assert evaluate(lower, d)["n_false_alarms"] > sc["n_false_alarms"]


def test_bad_input():
    d = _planted()
    with pytest.raises(ValueError, match="target_far"):
        design_roc(d, 1.5)
    with pytest.raises(ValueError, match="mu"):
        design_roc(d, 0.01, mus=(1.0,))
    with pytest.raises(ValueError, match="not finite"):
        design_set(np.full((2, 50, 3), np.nan), np.zeros((2, 50)), dt=0.1, warmup=5, grace=0)
    with pytest.raises(ValueError, match="no faulty"):
        design_set(np.zeros((2, 50, 3)), np.zeros((2, 50)), dt=0.1, warmup=5, grace=0)
    with pytest.raises(ValueError, match="warmup"):
        design_set(np.zeros((2, 50, 3)), np.ones((2, 50)), dt=0.1, warmup=60, grace=0)
    with pytest.raises(ValueError, match="objective"):
        design_gradient(d, 0.01, objective="auc")
    with pytest.raises(ValueError, match="drift"):
        design_cusum(d, 0.01, drifts=(-1.0,))
