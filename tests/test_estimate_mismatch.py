"""Fault-size estimation judged on mismatched plants (experiments._diagnosis_mismatch and
_diagnosis_chain): the coverage arithmetic on planted cases with known answers, the
mismatched-plant records, the alarm/decision locator and the name- and window-free chain."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import mvem_jax as mj
from experiments import _diagnosis_chain as dc
from experiments import _diagnosis_mismatch as dm

# ----------------------------------------------------------------- coverage arithmetic


def _binomial_tol(p, n, k=4.0):
    return k * np.sqrt(p * (1 - p) / n)


def test_z95_is_the_normal_quantile():
    assert dm.Z95 == pytest.approx(stats.norm.ppf(0.975), abs=1e-12)


def test_coverage_of_unbiased_estimates_with_known_sigma():
    rng = np.random.default_rng(0)
    n = 20_000
    true = rng.uniform(-0.2, 0.2, n)
    std = rng.uniform(0.001, 0.01, n)  # each estimate its own, correct, sigma
    est = true + std * rng.standard_normal(n)
    expected = stats.norm.cdf(dm.Z95) - stats.norm.cdf(-dm.Z95)  # 0.95
    assert dm.coverage(est, std, true) == pytest.approx(expected, abs=_binomial_tol(0.95, n))
    # a stated sigma half the real one covers P(|Z| <= 1.96/2)
    half = 2 * stats.norm.cdf(dm.Z95 / 2) - 1
    assert dm.coverage(est, std / 2, true) == pytest.approx(half, abs=_binomial_tol(half, n))


@pytest.mark.parametrize("bias_in_sigmas", [0.5, 1.0, 2.0])
def test_coverage_with_a_known_bias(bias_in_sigmas):
    rng = np.random.default_rng(1)
    n = 20_000
    true = np.full(n, 0.1)
    std = np.full(n, 0.002)
    est = true + bias_in_sigmas * std + std * rng.standard_normal(n)
    expected = (stats.norm.cdf(dm.Z95 - bias_in_sigmas)
                - stats.norm.cdf(-dm.Z95 - bias_in_sigmas))
    got = dm.coverage(est, std, true)
    assert got == pytest.approx(expected, abs=_binomial_tol(expected, n))
    assert got < 0.95 - 3 * _binomial_tol(0.95, n, 1.0)  # a bias always costs coverage
    s = dm.summarise([{"estimate": e, "std": d, "true": t} for e, d, t in
                      zip(est, std, true)])
    assert s["coverage_95"] == pytest.approx(got)
    # the bias in % of |true|: 100·b·σ/0.1
    assert s["bias_pct"] == pytest.approx(100 * bias_in_sigmas * 0.002 / 0.1, abs=0.06)


def test_coverage_interval_is_clopper_pearson():
    for k, n in ((47, 50), (50, 50), (0, 20), (113, 120)):
        ref = stats.binomtest(k, n).proportion_ci(0.95, method="exact")
        lo, hi = dm.coverage_interval(k, n)
        assert lo == pytest.approx(ref.low, abs=1e-9)
        assert hi == pytest.approx(ref.high, abs=1e-9)


def test_mismatch_variance_restores_coverage():
    # estimates of an absent fault spread by a mismatch tau the stated sigma misses
    rng = np.random.default_rng(2)
    n, tau, s = 20_000, 0.004, 0.001
    cal = tau * rng.standard_normal(n) + s * rng.standard_normal(n)
    tau2 = dm.mismatch_variance(cal, np.full(n, s))
    assert np.sqrt(tau2) == pytest.approx(tau, rel=0.03)
    # scored estimates with the same error law: plain sigma under-covers, inflated ~0.95
    true = np.full(n, 0.15)
    est = true + tau * rng.standard_normal(n) + s * rng.standard_normal(n)
    plain = 2 * stats.norm.cdf(dm.Z95 * s / np.hypot(s, tau)) - 1
    assert dm.coverage(est, np.full(n, s), true) == pytest.approx(
        plain, abs=_binomial_tol(plain, n))
    infl = dm.coverage(est, np.full(n, np.sqrt(s**2 + tau2)), true)
    assert infl == pytest.approx(0.95, abs=_binomial_tol(0.95, n) + 0.005)
    # no mismatch: tau 0 (the estimate spread within the stated sigma)
    assert dm.mismatch_variance(0.5 * s * rng.standard_normal(100), np.full(100, s)) == 0.0


def test_coverage_errors():
    with pytest.raises(ValueError, match="shape"):
        dm.coverage([1.0, 2.0], [1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="std"):
        dm.coverage([1.0], [-1.0], [1.0])
    with pytest.raises(ValueError, match="non-empty"):
        dm.mismatch_variance([], [])


# ---------------------------------------------------------------------- the plants


def test_sensor_lag_is_the_plants_lag():
    """The study's lag on the true outputs: at rest on a constant; on a ramp y = t its
    lag settles at exactly τ (the discretisation is exact for an output linear between
    samples); τ = 0 leaves the column as it is."""
    t = 0.1 * np.arange(400)
    x = np.stack([t, np.full_like(t, 3.0), 2.0 * t, t], axis=1)
    tau = (0.5, 0.3, 1.0, 0.0)
    y = dm.sensor_lag(x, tau, dt=0.1)
    np.testing.assert_allclose(y[-1, 0], t[-1] - 0.5, rtol=1e-12)
    np.testing.assert_allclose(y[:, 1], 3.0, rtol=1e-12)
    np.testing.assert_allclose(y[-1, 2], 2.0 * (t[-1] - 1.0), rtol=1e-12)
    np.testing.assert_array_equal(y[:, 3], x[:, 3])
    with pytest.raises(ValueError, match="tau_s"):
        dm.sensor_lag(x, (0.1, 0.1))


@pytest.mark.slow  # three closed-loop records (~9 s)
def test_mismatched_records_differ_from_the_nominal_one():
    ctrl = mj.default_controller(mj.EngineParams())
    key = jax.random.key(5)
    n = 120
    faults = mj.make_faults({"injector": (-0.15, 60 * 0.1 - 0.05, np.inf)})
    rec = {p: dm.make_record(p, key, ctrl, None, n=n, faults=faults)
           for p in ("exact_replay", "fleet", "sensor_lag")}
    y0 = rec["exact_replay"]["y_meas"]
    np.testing.assert_array_equal(rec["exact_replay"]["throttle"], rec["fleet"]["throttle"])
    # the fleet member is another engine (its own parameters), nominal fields elsewhere
    P = rec["fleet"]["params"]
    assert float(P.V_i) != float(mj.EngineParams().V_i)
    assert float(P.p_a) == float(mj.EngineParams().p_a)
    # the same throttle and noise: only the engine differs, by far more than rounding
    assert np.abs(rec["fleet"]["y_meas"] / y0 - 1).max() > 1e-3
    # sensor lags: the same noise, the AFR (not lagged) identical, the others not
    lag = rec["sensor_lag"]["y_meas"]
    np.testing.assert_allclose(lag[:, 3], y0[:, 3], rtol=1e-12)
    assert np.abs(lag[:, 2] / y0[:, 2] - 1).max() > 1e-4
    with pytest.raises(ValueError, match="plant"):
        dm.plant_of("diesel", key)


@pytest.mark.slow
def test_adiabatic_record_differs_from_the_isothermal_one():
    ctrl = mj.default_controller(mj.EngineParams())
    key = jax.random.key(6)
    faults = mj.make_faults({"air_leak": (0.1, 60 * 0.1 - 0.05, np.inf)})
    ad = dm.make_record("adiabatic", key, ctrl, None, n=120, faults=faults, noise=0.0)
    iso = dm.make_record("exact_replay", key, ctrl, None, n=120, faults=faults, noise=0.0)
    assert ad["options"].pressure_form == "adiabatic"
    # noise-free: every difference is the manifold model's; the pressure and the manifold
    # temperature differ by more than 0.1 % somewhere in the record
    for j in (1, 2):
        assert np.abs(ad["y_meas"][:, j] / iso["y_meas"][:, j] - 1).max() > 1e-3, j
    nd = dm.make_record("no_delay", key, ctrl, None, n=120, faults=faults, noise=0.0)
    assert np.abs(nd["y_meas"] / iso["y_meas"] - 1).max() > 1e-4


# ------------------------------------------------------------------------ the chain


def test_locate_alarm_and_decision():
    alarm = np.zeros(100, bool)
    dec = np.zeros(100, int)
    alarm[30:45] = True
    dec[31:33] = 2
    dec[33:45] = 5
    assert dc.locate(alarm, dec, 20, 80, window=30) == (30, 5)
    assert dc.locate(alarm, dec, 20, 80, window=3) == (30, 2)
    assert dc.locate(alarm, dec, 50, 80) == (None, 0)  # no alarm in the search range
    assert dc.locate(alarm, np.zeros(100, int), 20, 80) == (30, 0)  # alarm, no decision
    with pytest.raises(ValueError, match="k_lo"):
        dc.locate(alarm, dec, 50, 40)
    with pytest.raises(ValueError, match="alarm and decision"):
        dc.locate(alarm, dec[:50], 0, 10)


def test_headline_labels_exact_replay():
    row = {"n": 1, "mean_abs_rel_error_pct": 1.0, "median_abs_rel_error_pct": 1.0,
           "worst_abs_rel_error_pct": 1.0, "bias_pct": 1.0, "coverage_95": 0.5,
           "coverage_95_inflated": 0.9}
    summ = {p: {"replay": {"all": row, "injector": row}} for p in ("exact_replay", "fleet")}
    h = dm.headline(summ)
    assert h["exact_replay"]["label"].startswith("exact replay")
    assert h["fleet"]["label"] == "mismatched plant"
    assert h["fleet"]["replay"]["lowest_fault_coverage"]["fault"] == "injector"


@pytest.mark.slow
def test_chain_without_name_or_window_on_a_planted_fault():
    """A detector trained on the nominal engine; one planted pressure-sensor fault in a
    Table 4-like record: the chain decides the right fault, its onset within 3 samples,
    and the estimate within 3 % of the truth."""
    import fdi

    det = dc.train_detector(0, log=lambda *_: None)
    out = dc.run_chain(det, plants=("exact_replay",), n_trials=1, seed=3, log=lambda *_: None)
    rows = {r["fault"]: r for r in out["rows"]}
    assert set(rows) == {n for n, _ in fdi.TABLE4_ONSETS}
    r = rows["pressure_sensor"]
    assert r["right"], r
    assert abs(r["onset_error_samples"]) <= 3
    assert abs(r["estimate"] / r["true"] - 1) < 0.03
    assert out["summary"]["exact_replay"]["right_decision"] >= 5 / 6


@pytest.mark.slow
def test_study_on_the_exact_replay_plant_is_accurate():
    out = dm.run_study(n_trials=1, n_calibration=1, plants=("exact_replay",),
                       starts=("replay",), log=lambda *_: None)
    s = out["summary"]["exact_replay"]["replay"]["all"]
    assert s["n"] == 6
    assert s["worst_abs_rel_error_pct"] < 3.0
    assert "coverage_95_inflated" in s
    assert jnp.isfinite(jnp.asarray([r["std"] for r in out["rows"]])).all()


@pytest.mark.slow  # 24 fleet records, 144 estimates (a few minutes on 2 busy cores)
def test_fleet_coverage_is_restored_near_its_target():
    """On fleet members the stated sigma misses the mismatch: the plain 95 % intervals
    cover clearly less than 95 %; inflated by the mismatch spread of 12 fault-free
    members, they cover near 95 % (the Clopper-Pearson interval of the count holds 0.95
    and the coverage is at least 0.85)."""
    out = dm.run_study(n_trials=12, n_calibration=12, plants=("fleet",), starts=("replay",),
                       log=lambda *_: None)
    s = out["summary"]["fleet"]["replay"]["all"]
    assert s["n"] == 72
    assert s["coverage_95_ci"][1] < 0.95 and s["coverage_95"] < 0.8
    lo, hi = s["coverage_95_inflated_ci"]
    assert lo <= 0.95 <= hi and s["coverage_95_inflated"] >= 0.85
