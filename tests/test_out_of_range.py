"""Fault shapes beyond the multiplicative step (drift, intermittent, offset, stuck), the
nominal path unchanged by them, the `unknown` rule, the out-of-range scores, and the
tuned lambda loop against its linearisation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fdi
import mvem_jax as mj

P = mj.EngineParams()
DT = 0.1
TIMES = DT * np.arange(80)


def _at(faults, fn):
    return np.asarray(jax.vmap(getattr(faults, fn))(jnp.asarray(TIMES)))


# ------------------------------------------------------------------ the shapes, by hand


def test_intermittent_drift_offset_stuck_by_hand():
    f = mj.make_faults({
        "speed_sensor": {"magnitude": 0.1, "onset_s": 0.95, "end_s": 4.95, "period_s": 1.0,
                         "duty": 0.3},
        "pressure_sensor": {"offset": 0.05, "onset_s": 1.95, "end_s": 2.95},
        "temperature_sensor": {"offset": 290.0, "stuck": 1, "onset_s": 0.95, "end_s": 1.95},
        "afr_sensor": {"magnitude": 0.2, "onset_s": 0.95, "end_s": 6.95, "ramp_s": 4.0},
        "injector": (-0.15, 2.95, 3.95)})
    k = np.arange(TIMES.size)
    active = _at(f, "active")
    # intermittent: on for the first 30 % of each 1-s period from 0.95 s, inside the window
    phase = np.mod(TIMES - 0.95, 1.0)
    on = (TIMES >= 0.95) & (TIMES < 4.95) & (phase < 0.3)
    np.testing.assert_array_equal(active[:, 0], np.where(on, 0.1, 0.0))
    assert [int(i) for i in np.flatnonzero(on)] == [10, 11, 12, 20, 21, 22, 30, 31, 32, 40,
                                                    41, 42]
    # drift: 0.2 · (t − 0.95) / 4 from the onset, then 0.2, off after 6.95 s
    ramp = np.where((TIMES >= 0.95) & (TIMES < 6.95),
                    0.2 * np.clip((TIMES - 0.95) / 4.0, 0, 1), 0.0)
    np.testing.assert_allclose(active[:, 3], ramp, rtol=1e-14, atol=1e-16)
    off, stuck = (np.asarray(x) for x in jax.vmap(f.sensor_offsets)(jnp.asarray(TIMES)))
    np.testing.assert_array_equal(off[:, 1], np.where((k >= 20) & (k < 30), 0.05, 0.0))
    np.testing.assert_array_equal(stuck[:, 2], (k >= 10) & (k < 20))
    assert not stuck[:, [0, 1, 3]].any()
    # the readings: y·(1 + f) + offset; the stuck sensor reads 290 K alone
    y = np.array([2500.0, 0.6, 297.0, 14.7])
    meas = np.asarray(jax.vmap(lambda a, o, s: mj.measure(jnp.asarray(y), a, offset=o, stuck=s))(
        jnp.asarray(active), jnp.asarray(off), jnp.asarray(stuck)))
    want = y * (1 + active[:, :4]) + off
    want[:, 2] = np.where(stuck[:, 2], 290.0, want[:, 2])
    np.testing.assert_array_equal(meas, want)
    # labels: the first fault in force; the offset and the stuck sensor count
    force = _at(f, "in_force")
    lab = np.where(force.any(-1), np.argmax(force, -1) + 1, 0)
    assert lab[10] == 1 and lab[13] == 3 and lab[25] == 2 and lab[23] == 2 and lab[35] == 4
    assert lab[5] == 0 and lab[75] == 0


@pytest.mark.slow  # three simulator paths compiled
def test_new_shapes_in_the_simulators():
    """The open loop, the closed loop and the batched kernel read the new shapes alike:
    y_meas = y_true·(1 + f) + offset, or the stuck value (noise off)."""
    f = mj.make_faults({
        "speed_sensor": {"offset": 150.0, "onset_s": 0.95, "end_s": 2.95, "ramp_s": 1.0},
        "pressure_sensor": {"offset": 0.7, "stuck": 1, "onset_s": 1.45, "end_s": 3.45},
        "afr_sensor": {"magnitude": 0.2, "onset_s": 0.95, "end_s": 3.95, "period_s": 0.8,
                       "duty": 0.5}})
    a = jnp.full(45, 40.0).at[20:].set(30.0)
    ctrl = mj.default_controller(P)
    tr = mj.simulate_closed_loop(P, ctrl, a, faults=f)
    tb = mj.simulate_closed_loop_batch(P, ctrl, a[None], faults=f)
    off, stuck = (np.asarray(x) for x in jax.vmap(f.sensor_offsets)(tr.time_s))
    for t in (tr, jax.tree.map(lambda x: x[0], tb)):
        act = np.asarray(jax.vmap(f.active)(tr.time_s))[:, :4]
        want = np.asarray(t.y_true) * (1 + act) + off
        want = np.where(stuck, off, want)
        np.testing.assert_allclose(np.asarray(t.y_meas), want, rtol=1e-13)
    k = np.arange(45)
    assert np.all(np.asarray(tr.y_meas)[(k >= 15) & (k < 35), 1] == 0.7)
    np.testing.assert_allclose(np.asarray(tb.y_meas[0]), np.asarray(tr.y_meas), rtol=1e-9)
    np.testing.assert_array_equal(np.asarray(tb.label[0]), np.asarray(tr.label))
    assert np.asarray(tr.label)[12] == 1  # the offset alone labels the sample


@pytest.mark.slow  # three simulator paths compiled again (~20 s)
def test_nominal_multiplicative_path_bit_for_bit():
    """Multiplicative faults carry no new leaf (the program, hence every number, is the
    one without the new shapes), read exactly y·(1 + f) with noise off, and agree to
    rounding with the same faults spelled with the new fields at their neutral values."""
    base = mj.make_faults({"speed_sensor": (0.1, 2.95, 7.95), "afr_sensor": (0.2, 9.95, 14.95),
                           "air_leak": (0.1, 15.95, 20.95, 2.0),
                           "injector": (-0.15, 22.95, 27.95)})
    assert not base.shaped and not fdi.table4_faults(DT).shaped and len(jax.tree.leaves(base)) == 4
    assert len(jax.tree.leaves(mj.make_faults({"injector": (-0.1, 1.0, 2.0, 0.5)}))) == 4
    spelled = base.filled()
    assert spelled.shaped and len(jax.tree.leaves(spelled)) == 8
    ctrl = mj.default_controller(P)
    a = mj.make_schedule("ras", jax.random.key(4), 300).throttle_deg
    one = lambda f: mj.simulate_closed_loop(P, ctrl, a, faults=f, noise=0.01,
                                            key=jax.random.key(2))
    tr, tr2 = one(base), one(spelled)
    np.testing.assert_array_equal(np.asarray(tr.label), np.asarray(tr2.label))
    np.testing.assert_allclose(np.asarray(tr2.y_meas), np.asarray(tr.y_meas), rtol=1e-13)
    quiet = mj.simulate_closed_loop(P, ctrl, a, faults=base)
    np.testing.assert_array_equal(np.asarray(quiet.y_meas),
                                  np.asarray(quiet.y_true) * (1 + np.asarray(quiet.active)[:, :4]))
    act = np.asarray(quiet.active) != 0
    np.testing.assert_array_equal(np.asarray(quiet.label),
                                  np.where(act.any(-1), np.argmax(act, -1) + 1, 0))
    # measure: a zero offset and no stuck sensor change nothing, noise included
    y, act = jnp.array([2500.0, 0.6, 297.0, 14.7]), jnp.array([0.1, -0.15, 0.1, 0.2, 0, 0])
    k = jax.random.key(9)
    ref = y * (1.0 + act[:4])
    ref = ref * (1.0 + 0.01 * jax.random.normal(k, (4,), y.dtype))
    got = mj.measure(y, act, 0.01, k, offset=jnp.zeros(4), stuck=jnp.zeros(4, bool))
    np.testing.assert_array_equal(np.asarray(got), np.asarray(ref))
    np.testing.assert_array_equal(np.asarray(mj.measure(y, act, 0.01, k)), np.asarray(ref))


def test_new_fields_bad_input():
    with pytest.raises(ValueError, match="duty must be in"):
        mj.make_faults({"injector": {"magnitude": -0.1, "period_s": 2.0, "duty": 0.0}})
    with pytest.raises(ValueError, match="sensors only"):
        mj.make_faults({"air_leak": {"offset": 0.1}})
    with pytest.raises(ValueError, match="unknown fields"):
        mj.make_faults({"afr_sensor": {"magnitud": 0.1}})
    with pytest.raises(ValueError, match="stuck must be 0 or 1"):
        mj.make_faults({"afr_sensor": {"stuck": 0.5}})
    with pytest.raises(ValueError, match="period_s must be finite"):
        mj.FaultSet(jnp.zeros(6), jnp.zeros(6), jnp.full(6, 1.0), period_s=-jnp.ones(6))


# ------------------------------------------------------------ the unknown rule, scores


def test_unknown_rule_threshold_and_rejection():
    rng = np.random.default_rng(0)
    n = 1000
    fit = rng.uniform(0.0, 1.0, n)
    filtered = np.zeros((n, 7))
    filtered[np.arange(n), 1 + rng.integers(0, 6, n)] = fit
    filtered[:, 0] = 0.9  # no_fault's own output does not count as a fit
    labels = np.where(np.arange(n) < 800, 3, 0)
    alarm = np.arange(n) % 2 == 0
    tau = fdi.rejection_threshold(filtered, alarm, labels, share=0.1)
    sel = fit[alarm & (labels != 0)]
    assert tau == pytest.approx(np.quantile(sel, 0.1))
    assert np.mean(sel < tau) == pytest.approx(0.1, abs=0.01)
    dec = np.full(n, 3)
    out = np.asarray(fdi.reject_unknown(dec, filtered, alarm, tau))
    np.testing.assert_array_equal(out == fdi.UNKNOWN, alarm & (fit < tau))
    np.testing.assert_array_equal(out[out != fdi.UNKNOWN], 3)
    with pytest.raises(ValueError, match="share must be in"):
        fdi.rejection_threshold(filtered, alarm, labels, share=0.6)
    with pytest.raises(ValueError, match="nothing to calibrate"):
        fdi.rejection_threshold(filtered, alarm, np.zeros(n, int))


def test_score_out_of_range_by_hand():
    n = 100
    in_force = np.zeros((1, n, 6), bool)
    in_force[0, 20:30, [0, 5]] = True  # a pair at once
    in_force[0, 50:55, 3] = True  # an intermittent fault: two on-phases ...
    in_force[0, 60:65, 3] = True  # ... 5 samples apart: one episode with grace 10
    alarm = np.zeros((1, n), bool)
    alarm[0, 22:30] = True  # pair detected 0.2 s late
    alarm[0, 5] = True  # a false alarm (after the warm-up, fault-free)
    dec = np.zeros((1, n), int)
    dec[0, 22:26] = 6  # injector: one of the pair -> correct
    dec[0, 26:28] = 1  # speed: correct too
    dec[0, 28:30] = fdi.UNKNOWN
    s = fdi.score_out_of_range(alarm, dec, in_force, dt=0.1, warmup=2, grace=10)
    assert s["n_episodes"] == 2 and s["detection_probability"] == 0.5
    assert s["mean_delay_s"] == pytest.approx(0.2)
    assert s["fia"] == pytest.approx(6 / 8) and s["unknown_share"] == pytest.approx(2 / 8)
    # fault-free scored: 100 − warm-up 2 − (20..40) − (50..75) = 53 samples, one alarm
    assert s["far"] == pytest.approx(1 / 53)
    assert s["detected_per_fault"] == {"speed_sensor": 1.0, "injector": 1.0, "afr_sensor": 0.0}


def test_out_of_range_plans():
    cfg = fdi.TrainConfig.quick()
    long_plan, _ = fdi.scenario_plans(cfg, 0, 1)
    oor = [p for p in long_plan if p[0].startswith("oor:")]
    assert [p[0].split(":")[1] for p in oor] == list(fdi.OUT_OF_RANGE)
    assert set(fdi.OUT_OF_RANGE) == {"small", "large", "drift", "intermittent", "offset",
                                     "stuck", "double"}
    seeds = [p[1] for p in long_plan]
    assert len(set(seeds)) == len(seeds)  # fresh: no seed shared with another role
    big = np.asarray(fdi.out_of_range_faults("large", DT).magnitude)
    np.testing.assert_allclose(big, 4 * np.array(list(mj.PAPER_MAGNITUDES.values())))
    assert np.all(np.abs(big) <= mj.MAGNITUDE_RANGE[1])
    double = fdi.out_of_range_faults("double", DT)
    on = np.asarray(jax.vmap(double.in_force)(DT * jnp.arange(2070)))
    assert on.sum(-1).max() == 2  # two at once
    assert fdi.TrainConfig(controller="tuned").controller == "tuned"
    with pytest.raises(ValueError, match="controller must be one of"):
        fdi.TrainConfig(controller="fast")


# --------------------------------------------------------------- the tuned lambda loop


def _crossover(lin, gains, dt=DT):
    A, B, C, D = (np.asarray(x) for x in (lin.A, lin.B, lin.C, lin.D))
    w = np.logspace(-5, 2, 7000)
    G = np.array([C[3] @ np.linalg.solve(1j * wi * np.eye(7) - A, B[:, 1]) + D[3, 1]
                  for wi in w])
    kp, ki, kd = float(gains.kp), float(gains.ki), float(gains.kd)
    # e = AFR − 14.7 is *added* to the fuel: the loop gain is −G·C, with the hold's dt/2
    L = -G * (kp + ki / (1j * w) + kd * 1j * w) * np.exp(-0.5j * w * dt)
    i = int(np.argmax(np.abs(L) < 1.0))
    return w[i], 180.0 + np.degrees(np.angle(L[i]))


@pytest.mark.slow  # the tuning's 1-ms step response and three linearisations
def test_tuned_crossover_near_1_rad_s_and_faster_afr():
    table = mj.calibrate_feedforward(P)
    tuned = mj.controller_gains("tuned", P, table)
    info = mj.tune_pid(P, table)[1]
    assert mj.controller_gains("paper") is mj.paper_gains()
    design = 1.0 / (info["tau_c_s"] + info["theta_s"])  # SIMC: L ≈ e^(−θs)/((τc + θ)s)
    for a in (20.0, 40.0, 60.0):
        lin = mj.linearize(P, a, float(table(a)))
        wc, pm = _crossover(lin, tuned)
        wp, _ = _crossover(lin, mj.paper_gains())
        assert pm > 45.0 and wp < 0.01
        if a == 20.0:  # the tuning point: the SIMC design crossover
            assert wc == pytest.approx(design, rel=0.25)
        else:  # lower loop gain at wider throttle: a lambda loop near 1 rad/s
            assert 0.5 < wc < 2.0
    # an injector fault at 40 deg: the tuned loop brings the AFR back to 14.7 within
    # seconds; the paper's loop has not after 20 s
    f = mj.make_faults({"injector": (-0.15, 1.0, np.inf)})
    th = jnp.full(230, 40.0)
    both = jax.vmap(lambda g: mj.simulate_closed_loop(P, mj.Controller(table, g), th,
                                                      faults=f))(
        jax.tree.map(lambda *x: jnp.stack(x), tuned, mj.paper_gains()))
    afr = np.asarray(both.y_meas[:, :, 3])
    settle = [int(np.flatnonzero(np.abs(r[10:] - 14.7) > 0.05)[-1]) + 1 for r in afr]
    assert settle[0] * DT < 6.0 and settle[1] * DT > 20.0, settle


def test_pid_flags():
    from fdi.commands.cli import build_parser

    p = build_parser()
    assert p.parse_args(["reproduce", "--out", "x", "--pid", "tuned"]).pid == "tuned"
    assert p.parse_args(["reproduce", "--out", "x"]).pid == "paper"
    assert p.parse_args(["robustness", "--out", "x", "--pid", "tuned"]).pid == "tuned"
    assert p.parse_args(["simulate", "--out", "x.csv", "--pid", "tuned"]).gains == "tuned"
    assert p.parse_args(["simulate", "--out", "x.csv", "--gains", "none"]).gains == "none"
    with pytest.raises(SystemExit):
        p.parse_args(["reproduce", "--out", "x", "--pid", "fast"])
    with pytest.raises(ValueError, match="did you mean 'tuned'"):
        mj.controller_gains("tune")
