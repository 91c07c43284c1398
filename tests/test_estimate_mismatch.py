"""Fault-size estimation judged on mismatched plants (experiments._diagnosis_mismatch and
_diagnosis_chain): the coverage and leave-one-kind-out arithmetic on planted cases with
known answers, the plant-variant records, the whole-record alarm search and the name- and
window-free chain."""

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


# ------------------------------------------------ leave one kind out (planted rows)


MISMATCH_KINDS = tuple(k for k in dm.PLANTS if k != "nominal")


def test_plant_kinds_are_the_library_presets():
    assert dm.PLANTS == tuple(mj.PLANT_NAMES)
    assert dm.CONTROL == "nominal" and mj.PLANT_PRESETS["nominal"] == {}


def test_calibration_kinds_leave_the_scored_kind_and_the_control_out():
    for kind in dm.PLANTS:
        pool = dm.calibration_kinds(kind)
        assert kind not in pool and "nominal" not in pool and pool, kind
        assert all(not dm.shares_departure(k, kind) for k in pool)
    # the control is scored with tau of every mismatch kind
    assert dm.calibration_kinds("nominal") == MISMATCH_KINDS
    # a composite and its parts never calibrate each other
    assert dm.calibration_kinds("dispersion") == ("fuel_film_map", "slow_ego",
                                                   "coloured_noise", "drift", "adiabatic")
    assert dm.calibration_kinds("mismatched") == ("drift", "adiabatic")
    assert dm.calibration_kinds("drift") == ("fuel_film_map", "slow_ego", "coloured_noise",
                                             "adiabatic", "dispersion", "mismatched")
    assert dm.calibration_kinds("drift", ("nominal", "drift", "adiabatic")) == ("adiabatic",)
    with pytest.raises(ValueError, match="plant"):
        dm.calibration_kinds("diesel")


def _cal_rows(values):
    """Fault-free rows {kind: [(estimate, std), ...]} for (replay, injector), plus a row
    of another fault and another start per kind that must not enter injector's tau."""
    rows = []
    for kind, pairs in values.items():
        rows += [{"plant": kind, "start": "replay", "fault": "injector", "estimate": e,
                  "std": s} for e, s in pairs]
        rows += [{"plant": kind, "start": "replay", "fault": "air_leak", "estimate": 0.5,
                  "std": 0.0},
                 {"plant": kind, "start": "measured", "fault": "injector", "estimate": 0.5,
                  "std": 0.0}]
    return rows


def _tau2(values, kind):
    out = dm.calibrate(_cal_rows(values), (kind,), ("replay",), ("injector",))
    return (out["leave_one_out"][kind, "replay", "injector"],
            out["same_kind"].get((kind, "replay", "injector")), out["pool"][kind])


def test_leave_one_out_tau_is_the_other_kinds_formula():
    values = {"nominal": [(0.3, 0.0)], "slow_ego": [(0.05, 0.001), (-0.07, 0.001)],
              "drift": [(0.03, 0.01), (-0.01, 0.01)], "adiabatic": [(0.02, 0.0)]}
    loo, same, pool = _tau2(values, "slow_ego")
    # the other mismatch kinds only: mean(e^2) = 0.0014/3, mean(s^2) = 0.0002/3
    assert pool == ("drift", "adiabatic")
    assert loo == pytest.approx(4e-4, rel=1e-12)  # tau = 0.02
    # the oracle: slow_ego's own rows, (0.0025 + 0.0049)/2 - 1e-6
    assert same == pytest.approx(0.0037 - 1e-6, rel=1e-12)
    # the scored kind's own rows and the control's never move its tau ...
    for changed in ({"slow_ego": [(0.9, 0.0)] * 5}, {"nominal": [(-0.8, 0.0)] * 3}):
        loo2, same2, _ = _tau2({**values, **changed}, "slow_ego")
        assert loo2 == loo
        assert ("slow_ego" in changed) == (same2 != same)
    # ... another kind's rows do
    loo3, _, _ = _tau2({**values, "drift": [(0.05, 0.01), (-0.01, 0.01)]}, "slow_ego")
    assert loo3 == pytest.approx((0.0025 + 0.0001 + 0.0004) / 3 - 0.0002 / 3, rel=1e-12)
    # the control is calibrated by every mismatch kind, the spread below sigma gives 0
    loo_n, same_n, pool_n = _tau2(values, "nominal")
    assert pool_n == ("slow_ego", "drift", "adiabatic")
    assert loo_n == pytest.approx((0.0025 + 0.0049 + 0.0014) / 5 - 0.000202 / 5, rel=1e-12)
    assert same_n == pytest.approx(0.09)
    with pytest.raises(ValueError, match="no calibration kind"):
        dm.calibrate(_cal_rows({"nominal": [(0.1, 0.0)]}), ("nominal",), ("replay",),
                     ("injector",))


def test_summarise_inflates_each_row_by_its_own_tau():
    rows = [{"estimate": 0.13, "std": 0.01, "true": 0.10, "tau2": 4e-4, "tau2_oracle": 0.0},
            {"estimate": 0.21, "std": 0.01, "true": 0.20, "tau2": 0.0, "tau2_oracle": 0.0}]
    s = dm.summarise(rows)
    # plain: 0.03 > 1.96·0.01 misses, 0.01 covered; inflated: 1.96·sqrt(5e-4) = 0.044
    assert s["coverage_95"] == 0.5
    assert s["coverage_95_inflated"] == 1.0
    assert s["coverage_95_inflated_oracle_same_kind"] == 0.5
    assert s["tau"] == pytest.approx(np.sqrt(2e-4))
    assert "coverage_95_inflated" not in dm.summarise([{k: v for k, v in r.items()
                                                        if k != "tau2"} for r in rows])


# ---------------------------------------------------------------------- the plants


@pytest.mark.slow  # one short record per preset (~30 s, a compile each)
def test_each_preset_record_is_finite_and_differs_from_the_nominal_one():
    from fdi._diagnosis._closed_loop_fwd import fault_activity, simulate_record

    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    key = jax.random.key(5)
    n = 200
    faults = mj.make_faults({"injector": (-0.15, 60 * 0.1 - 0.05, np.inf)})
    rec = {p: dm.make_record(p, key, ctrl, None, n=n, faults=faults) for p in dm.PLANTS}
    y0 = rec["nominal"]["y_meas"]
    # the control is the estimator's own loop (fdi's replay rollout), to rounding
    _, k_sched, k_noise = jax.random.split(key, 3)
    act = fault_activity(0.1 * jnp.arange(n), faults.magnitude, faults.onset_s, faults.end_s)
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    ref = simulate_record(P, ctrl, rec["nominal"]["throttle"], jnp.zeros(n), act, f64(0.0),
                          f64(dm.NOISE), k_noise, dt=0.1)
    np.testing.assert_allclose(y0, np.asarray(ref.y_meas), rtol=1e-10)
    for p in dm.PLANTS[1:]:
        y = rec[p]["y_meas"]
        assert y.shape == (n, 4) and np.all(np.isfinite(y)), p
        np.testing.assert_array_equal(rec[p]["throttle"], rec["nominal"]["throttle"])
        assert np.abs(y / y0 - 1).max() > 2e-4, p  # the drift: 7e-4 in 20 s
    # the dispersed kinds run another engine, the others the nominal one
    for p in dm.PLANTS:
        moved = float(rec[p]["params"].V_i) != float(P.V_i)
        assert moved == (p in ("dispersion", "mismatched")), p
    # physics: the film map changes the true AFR
    afr = lambda p: rec[p]["y_true"][:, 3]  # noqa: E731
    assert np.abs(afr("fuel_film_map") / afr("nominal") - 1).max() > 1e-2
    assert rec["adiabatic"]["plant"].adiabatic
    # coloured noise: the pressure reading's noise is correlated sample to sample
    def lag1(p):
        e = rec[p]["y_meas"][100:, 1] / rec[p]["y_true"][100:, 1] - 1
        e = e - e.mean()
        return float(np.sum(e[1:] * e[:-1]) / np.sum(e * e))
    assert lag1("coloured_noise") > 0.5 and abs(lag1("nominal")) < 0.3
    with pytest.raises(ValueError, match="plant"):
        dm.plant_of("diesel", key)


# ------------------------------------------------------------------------ the chain


def test_alarm_episodes_are_searched_over_the_whole_record():
    alarm = np.zeros(300, bool)
    alarm[5:8] = True  # before any fault
    alarm[30:40] = True
    alarm[43:45] = True  # a 3-sample gap: the same episode
    alarm[80:82] = True  # 35 quiet samples later: a new one
    alarm[195:215] = True  # starts before the onset at 200: masks that fault
    eps = dc.alarm_episodes(alarm, quiet=20)
    assert eps == [(5, 8), (30, 45), (80, 82), (195, 215)]
    assert dc.alarm_episodes(alarm, quiet=40) == [(5, 82), (195, 215)]
    assert dc.alarm_episodes(np.zeros(10, bool)) == []
    taken, spare = dc.attribute([a for a, _ in eps], [30, 200, 270], search=60)
    assert taken == {0: 1}  # onset 30: the episode from 30; 200 masked; 270 missed
    assert spare == [0, 2, 3]
    with pytest.raises(ValueError, match="quiet"):
        dc.alarm_episodes(alarm, quiet=0)
    with pytest.raises(ValueError, match="alarm"):
        dc.alarm_episodes(alarm.reshape(2, -1))


def test_decide_picks_the_most_frequent_decision():
    dec = np.zeros(100, int)
    dec[31:33] = 2
    dec[33:45] = 5
    assert dc.decide(dec, 30, window=30) == 5
    assert dc.decide(dec, 30, window=3) == 2
    assert dc.decide(dec, 60) == 0
    with pytest.raises(ValueError, match="k_a"):
        dc.decide(dec, 100)


def test_headline_labels_the_control():
    row = {"n": 1, "mean_abs_rel_error_pct": 1.0, "median_abs_rel_error_pct": 1.0,
           "worst_abs_rel_error_pct": 1.0, "bias_pct": 1.0, "coverage_95": 0.5,
           "coverage_95_inflated": 0.9, "coverage_95_inflated_oracle_same_kind": 0.7}
    summ = {p: {"replay": {"all": row, "injector": row}} for p in ("nominal", "dispersion")}
    h = dm.headline(summ)
    assert h["nominal"]["label"].startswith("exact replay")
    assert h["dispersion"]["label"] == "mismatched plant"
    assert h["dispersion"]["replay"]["lowest_fault_coverage"]["fault"] == "injector"
    assert h["dispersion"]["replay"]["coverage_95_inflated"] == 0.9
    assert h["dispersion"]["replay"]["reference"] == {"label": "oracle, same kind",
                                                      "coverage_95_inflated": 0.7}


@pytest.mark.slow
def test_chain_without_name_or_window_on_a_planted_fault():
    """A detector trained on the nominal engine; the alarms of a Table 4 record of the
    nominal plant searched over the whole record: the chain decides the pressure-sensor
    fault right, its onset within 3 samples, and the estimate within 3 % of the truth."""
    import fdi

    det = dc.train_detector(0, log=lambda *_: None)
    out = dc.run_chain(det, plants=("nominal",), n_trials=1, seed=3, log=lambda *_: None)
    rows = {r["fault"]: r for r in out["rows"]}
    assert set(rows) == {n for n, _ in fdi.TABLE4_ONSETS}
    r = rows["pressure_sensor"]
    assert r["right"], r
    assert abs(r["onset_error_samples"]) <= 3
    assert abs(r["estimate"] / r["true"] - 1) < 0.03
    s = out["summary"]["nominal"]
    assert s["right_decision"] >= 5 / 6
    assert s["false_alarms"]["episodes"] == len(out["false_alarms"])


@pytest.mark.slow
def test_study_on_the_control_is_accurate_and_records_its_calibration():
    out = dm.run_study(n_trials=1, n_calibration=1, plants=("nominal",),
                       calibration_plants=("nominal", "drift"), starts=("replay",),
                       log=lambda *_: None)
    s = out["summary"]["nominal"]["replay"]["all"]
    assert s["n"] == 6
    assert s["worst_abs_rel_error_pct"] < 3.0
    assert out["config"]["tau_calibrated_on"] == {"nominal": ["drift"]}
    assert {r["plant"] for r in out["calibration_rows"]} == {"drift", "nominal"}
    assert jnp.isfinite(jnp.asarray([r["std"] for r in out["rows"]])).all()


@pytest.mark.slow  # 48 fault-free + 12 scored records, replay start (~3 min on 2 busy cores)
def test_dispersion_coverage_inflated_by_the_other_kinds():
    """On the dispersed engine the stated sigma misses the mismatch: the plain 95 %
    intervals cover far less than 95 %. Inflated by tau calibrated on the other mismatch
    kinds (leave one kind out: film map, slow EGO, coloured noise, drift, adiabatic; 8
    fault-free records each) the coverage rises (measured 0.32 -> 0.53 of 72) but stays
    clearly below 95 %: those kinds' spread does not predict a dispersion's. Only the
    same-kind tau (the oracle reference) brings it near 95 % (measured 0.97)."""
    pool = dm.calibration_kinds("dispersion")
    out = dm.run_study(n_trials=12, n_calibration=8, plants=("dispersion",),
                       calibration_plants=pool, starts=("replay",), log=lambda *_: None)
    assert out["config"]["tau_calibrated_on"] == {"dispersion": list(pool)}
    s = out["summary"]["dispersion"]["replay"]["all"]
    assert s["n"] == 72
    assert s["coverage_95_ci"][1] < 0.95 and s["coverage_95"] < 0.5
    assert s["coverage_95_inflated"] >= s["coverage_95"] + 0.1
    assert s["coverage_95_inflated_ci"][1] < 0.95
    lo, hi = s["coverage_95_inflated_oracle_same_kind_ci"]
    assert lo <= 0.95 <= hi
