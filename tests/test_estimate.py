"""Fault-size estimation: a planted magnitude is recovered from a short closed-loop
record (noise-free: to solver precision; with sensor noise: within a few standard errors,
which match the scatter), from a replayed and from a measured start, the onset too; and
each bad input raises its named error.

Compile time dominates: one 150-sample record shape for everything; the replayed and the
measured start are given the same simulated span (50 samples) so they share one compiled
fit; the onset fit is the only other one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj
from fdi._diagnosis._estimate import estimate_fault, replay_carries

N, DT = 150, 0.1
ONSET, END = 9.95, 14.95  # samples 100..149, the last 50 of the record
P = mj.EngineParams()
CTRL = mj.Controller(mj.paper_table(), mj.PAPER_GAINS)


def _throttle():
    return mj.random_amplitude_sequence(jax.random.key(4), N, low_deg=25.0, high_deg=55.0,
                                        hold_min_samples=15, hold_max_samples=40)


def _record(name, magnitude, noise, seed=0, onset=ONSET, end=END):
    faults = mj.make_faults({name: (magnitude, onset, end)})
    return mj.simulate_closed_loop(P, CTRL, _throttle(), faults=faults,
                                   noise=jnp.asarray(noise), key=jax.random.key(seed))


@pytest.fixture(scope="module")
def replay():
    return replay_carries(P, CTRL, _throttle())


# one case by default; each further fault name compiles its own estimator (slow set)
CASES = [("pressure_sensor", 0.15)] + [pytest.param(*c, marks=pytest.mark.slow) for c in
                                       (("afr_sensor", -0.1), ("air_leak", 0.1),
                                        ("injector", -0.15))]


@pytest.mark.parametrize("name,mag", CASES)
def test_recovers_planted_magnitude_noise_free(name, mag, replay):
    tr = _record(name, mag, 0.0)
    est = estimate_fault(P, CTRL, tr.throttle_deg, tr.y_meas, name, ONSET, END,
                         replay=replay)
    assert bool(est.success) and est.fault == name and est.span == (100, 100, 150)
    np.testing.assert_allclose(est.magnitude, mag, atol=1e-8)
    assert float(est.sigma) < 1e-8  # the model replays the record exactly


def test_noisy_estimates_scatter_as_their_standard_errors(replay):
    z = []
    for seed in range(4):
        tr = _record("air_leak", 0.1, 0.002, seed=seed)
        est = estimate_fault(P, CTRL, tr.throttle_deg, tr.y_meas, "air_leak", ONSET, END,
                             replay=replay)
        assert abs(float(est.magnitude) / 0.1 - 1) < 0.02
        np.testing.assert_allclose(est.sigma, 0.002, rtol=0.15)  # σ̂ ≈ the sensor noise
        z.append((float(est.magnitude) - 0.1) / float(est.magnitude_std))
    assert np.max(np.abs(z)) < 4.0


def test_measured_start(replay):
    # the model starts 20 samples before a 30-sample window from the measured outputs
    onset = 11.95
    for noise, tol in ((0.0, 5e-3), (0.002, 0.03)):
        tr = _record("injector", -0.15, noise, onset=onset)
        est = estimate_fault(P, CTRL, tr.throttle_deg, tr.y_meas, "injector", onset, END,
                             start="measured", fuel_kg_s=tr.fuel_kg_s, settle=20)
        assert est.span == (100, 120, 150)
        assert abs(float(est.magnitude) / -0.15 - 1) < tol


# slow: magnitude recovery stays in the default run; the onset search costs ~9 s more
@pytest.mark.slow
def test_onset_is_estimated_too(replay):
    tr = _record("afr_sensor", 0.2, 0.002, seed=3)
    est = estimate_fault(P, CTRL, tr.throttle_deg, tr.y_meas, "afr_sensor", 9.05, END,
                         estimate_onset=True, lead=10, replay=replay)
    # the given onset (sample 91) is 9 samples early; the profile over samples 81..101
    # finds the true first faulty sample, 100, i.e. onset (100 - 1/2)·dt = 9.95 s
    np.testing.assert_allclose(est.onset_s, ONSET, atol=1e-9)
    assert est.span == (81, 81, 150)
    assert abs(float(est.magnitude) / 0.2 - 1) < 0.02
    np.testing.assert_allclose(est.onset_std, DT / np.sqrt(12))  # a sharp step


# ---------------------------------------------------------------------------- errors


@pytest.fixture(scope="module")
def data():
    tr = _record("injector", -0.15, 0.0)
    return tr.throttle_deg, tr.y_meas


def test_named_errors(data, replay):
    thr, y = data
    call = lambda *a, **k: estimate_fault(P, CTRL, thr, y, *a, replay=replay, **k)
    with pytest.raises(ValueError, match="fault='valve'.*allowed names"):
        call("valve", ONSET, END)
    decisions = np.zeros(N, int)
    decisions[100:150] = 5  # the detector isolated the air leak (class 5), not 'injector'
    with pytest.raises(ValueError, match="not isolated in its window"):
        call("injector", ONSET, END, decisions=decisions)
    with pytest.raises(ValueError, match="outside the record"):
        call("injector", 20.0, 25.0)
    with pytest.raises(ValueError, match="outside the record"):
        call("injector", 0.0, 5.0)
    with pytest.raises(ValueError, match="holds 2 samples"):
        call("injector", 14.75, 20.0)
    with pytest.raises(ValueError, match="end_s"):
        call("injector", ONSET, 5.0)
    with pytest.raises(ValueError, match="exclude the start"):
        call("injector", ONSET, END, bounds=(0.05, 0.5), start_magnitude=-0.1)
    with pytest.raises(ValueError, match="exclude the default start"):
        call("injector", ONSET, END, bounds=(0.05, 0.5))
    with pytest.raises(ValueError, match="within"):
        call("injector", ONSET, END, bounds=(-2.0, 0.5))
    with pytest.raises(ValueError, match="starts too early"):
        call("injector", 0.55, 3.0, estimate_onset=True, lead=10)
    with pytest.raises(ValueError, match="needs fuel_kg_s"):
        estimate_fault(P, CTRL, thr, y, "injector", ONSET, END, start="measured")
    with pytest.raises(ValueError, match="start="):
        call("injector", ONSET, END, start="oracle")
    with pytest.raises(ValueError, match="y_meas"):
        estimate_fault(P, CTRL, thr, y[:, :3], "injector", ONSET, END)
    with pytest.raises(ValueError, match="weights"):
        call("injector", ONSET, END, weights=[0, 0, 0, 0])
    with pytest.raises(ValueError, match="decisions"):
        call("injector", ONSET, END, decisions=np.zeros(N - 1, int))
    # a temperature-sensor fault is invisible with the temperature output weighted out
    with pytest.raises(ValueError, match="leaves no trace"):
        call("temperature_sensor", ONSET, END, weights=[1, 1, 0, 1])


# ------------------------------------------------------------------------ experiment


@pytest.mark.slow
def test_diff_diagnosis_experiment_quick(tmp_path):
    from experiments.diff_diagnosis import main

    m = main(quick=True, out_dir=tmp_path, verbose=False)
    assert m["estimation"]["target_met"]
    assert m["estimation"]["worst_rel_error_pct_paper_fresh"] < 10.0
    for sig in m["signatures"].values():
        assert max(sig["fd_max_abs_error"].values()) < 1e-6
    for name in ("signatures.png", "estimates.png", "metrics.json", "numbers.npz",
                 "coverage.png", "mismatch.json"):
        assert (tmp_path / name).is_file()
    # the plant variants beside the control (the exact replay), labelled as such
    head = m["mismatch"]["headline"]
    assert head["nominal"]["label"].startswith("exact replay")
    assert set(head) == set(mj.PLANT_NAMES)
    assert head["nominal"]["replay"]["mean_abs_rel_error_pct"] < 2.0
    cal = m["mismatch"]["estimation"]["config"]["tau_calibrated_on"]
    assert all(k not in v and "nominal" not in v for k, v in cal.items())
    assert m["mismatch"]["chain"]["summary"]["nominal"]["right_decision"] >= 5 / 6
