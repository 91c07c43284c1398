"""The closed loop (FF table + discrete PID) against the model itself and docs/engine.md 7-9."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj

P = mj.EngineParams()
TABLE = mj.calibrate_feedforward(P)
CTRL = mj.Controller(TABLE, mj.PAPER_GAINS)
STAIR = mj.staircase()  # 20 -> 60 deg by 5 deg, 20 samples each


def test_calibrated_table_and_gain():
    np.testing.assert_allclose(np.asarray(TABLE.angles_deg), np.arange(20, 61, 5.0))
    for a, f in zip(np.asarray(TABLE.angles_deg), np.asarray(TABLE.fuel_kg_s)):
        ss = mj.steady_state(P, float(a), float(f))
        assert abs(float(P.L_th * ss.state.lam_s) - 14.7) < 1e-9
    np.testing.assert_allclose(np.asarray(TABLE.gain), np.asarray(TABLE.fuel_kg_s) /
                               np.arange(20, 61, 5.0))
    # interpolation is linear between nodes and clamped outside
    assert float(TABLE(22.5)) == pytest.approx(0.5 * float(TABLE.fuel_kg_s[0] + TABLE.fuel_kg_s[1]))
    assert float(TABLE(10.0)) == float(TABLE.fuel_kg_s[0])
    assert float(TABLE(80.0)) == float(TABLE.fuel_kg_s[-1])
    assert float(mj.paper_table()(40.0)) == 0.0028948


def test_ff_only_steady_afr_is_exact():
    a = jnp.concatenate([jnp.full(5, 30.0), jnp.full(250, 40.0)])
    tr = mj.simulate_closed_loop(P, mj.Controller(TABLE, feedback=False), a)
    assert abs(float(tr.y_meas[-1, 3]) - 14.7) < 1e-6


def test_staircase_settling_band_matches_feedforward_only():
    """The paper's PID is weak (docs/engine.md 9): the step-end AFR equals the FF-only loop to a
    few hundredths, and both lie in the band that the table error and the unsettled speed
    explain, computed here from the model: the FF-only steady AFR of the Table-2 table."""
    paper = mj.Controller(mj.paper_table(), mj.PAPER_GAINS)
    ff_only = mj.Controller(mj.paper_table(), feedback=False)
    cl = mj.simulate_closed_loop(P, paper, STAIR)
    ol = mj.simulate_closed_loop(P, ff_only, STAIR)
    end_cl = np.asarray(cl.y_meas[19::20, 3])
    end_ol = np.asarray(ol.y_meas[19::20, 3])
    assert np.max(np.abs(end_cl - end_ol)) < 0.03
    steady = np.array([float(P.L_th * mj.steady_state(P, a, f).state.lam_s) for a, f in
                       zip(np.arange(20, 61, 5.0), mj.PAPER_TABLE2_FUEL)])
    # band: within 0.3 AFR of the table's own steady AFR (speed not settled after 2 s)
    assert np.all(np.abs(end_cl - steady) < 0.3), (end_cl, steady)
    assert np.all((end_cl > 14.3) & (end_cl < 14.75))


def test_pid_sign_moves_afr_towards_setpoint():
    a = jnp.full(600, 20.0)  # 60 s at 20 deg with the Table-2 table (steady AFR 14.557)
    start = mj.simulate_closed_loop(P, mj.Controller(mj.paper_table(), feedback=False), a)
    right = mj.simulate_closed_loop(P, mj.Controller(mj.paper_table(), mj.PAPER_GAINS), a)
    wrong = mj.simulate_closed_loop(
        P, mj.Controller(mj.paper_table(), mj.PIDGains(kp=-1e-5)), a)
    afr0 = float(start.y_meas[-1, 3])
    assert float(right.y_meas[-1, 3]) > afr0 + 5e-3
    assert float(wrong.y_meas[-1, 3]) < afr0 - 5e-3
    # the PID share of the fuel stays tiny (docs/engine.md 9: <= 0.2 %)
    share = np.abs(np.asarray(right.controller.p + right.controller.i + right.controller.d))
    assert np.max(share / np.asarray(right.fuel_kg_s)) < 0.01


# docs/engine.md section 8 directions of the *measured* outputs (speed, p, T, AFR) at 40 deg
DIRECTIONS = {
    "speed_sensor": (+1, 0, 0, 0), "pressure_sensor": (0, +1, 0, 0),
    "temperature_sensor": (0, 0, +1, 0), "afr_sensor": (0, 0, 0, +1),
    "air_leak": (-1, -1, +1, -1), "injector": (-1, +1, 0, +1),
}


@pytest.mark.parametrize("fault", list(DIRECTIONS))
def test_fault_directions_closed_loop(fault):
    a = jnp.full(150, 40.0)
    healthy = mj.simulate_closed_loop(P, CTRL, a)
    f = mj.make_faults({fault: (mj.PAPER_MAGNITUDES[fault], 5.0, 15.0)})
    tr = mj.simulate_closed_loop(P, CTRL, a, faults=f)
    k = 140  # 9 s into the fault
    d_meas = np.asarray(tr.y_meas[k] - healthy.y_meas[k]) / np.asarray(healthy.y_meas[k])
    d_true = np.asarray(tr.y_true[k] - healthy.y_true[k]) / np.asarray(healthy.y_true[k])
    for i, s in enumerate(DIRECTIONS[fault]):
        if s == 0:  # the AFR-sensor fault acts through the PID (richer mixture): small moves
            assert abs(d_meas[i]) < (1e-2 if fault == "afr_sensor" else 2e-3), (fault, i, d_meas)
        else:
            assert np.sign(d_meas[i]) == s and abs(d_meas[i]) > 1e-3, (fault, i, d_meas)
    if fault.endswith("_sensor"):
        idx = ["speed_sensor", "pressure_sensor", "temperature_sensor", "afr_sensor"].index(fault)
        ratio = float(tr.y_meas[k, idx] / tr.y_true[k, idx])
        np.testing.assert_allclose(ratio, 1 + mj.PAPER_MAGNITUDES[fault], rtol=1e-12)
        if fault != "afr_sensor":  # only the AFR sensor feeds back (docs/engine.md 8)
            assert np.max(np.abs(d_true)) < 1e-9
        else:  # the PID adds fuel against the lean reading: the true AFR goes rich
            assert d_true[3] < 0
    labels = np.asarray(tr.label)
    assert np.all(labels[50:150] == 1 + mj.fault_index(fault)) and np.all(labels[:50] == 0)


def test_empty_film_start_overshoot():
    tr = mj.simulate_closed_loop(P, CTRL, STAIR, start="empty_film")
    peak = 100 * (float(np.max(np.asarray(tr.afr_instant))) / 14.7 - 1)
    assert 37.0 <= peak <= 39.0, peak
    x20 = float(mj.submodels.film_fraction(P, 20.0))
    assert peak == pytest.approx(100 * (1 / (1 - x20) - 1), abs=0.05)
    steady = mj.simulate_closed_loop(P, CTRL, STAIR)
    assert float(np.max(np.asarray(steady.afr_instant[:20]))) < 14.7 + 1e-6


# slow: test_batched checks the batched kernel against vmap of single runs by default
@pytest.mark.slow
def test_vmap_batch_equals_single_runs():
    keys = jax.random.split(jax.random.key(0), 3)
    sched = jax.vmap(lambda k: mj.make_schedule("prbs", k, 60))(keys)
    faults = jax.vmap(lambda m, i: mj.FaultSet(jnp.zeros(6).at[i].set(m), jnp.full(6, 2.0),
                                               jnp.full(6, 4.0)))(
        jnp.array([0.0, 0.1, -0.15]), jnp.array([0, 4, 5]))

    def run(s, f, k):
        return mj.simulate_closed_loop(P, CTRL, s.throttle_deg,
                                       fuel_offset_kg_s=s.fuel_offset_kg_s, faults=f,
                                       noise=0.002, key=k)

    batch = jax.jit(jax.vmap(run))(sched, faults, keys)
    assert np.all(np.asarray(batch.ok))
    for b in range(3):
        single = run(jax.tree.map(lambda x: x[b], sched), jax.tree.map(lambda x: x[b], faults),
                     keys[b])
        np.testing.assert_allclose(np.asarray(batch.y_meas[b]), np.asarray(single.y_meas),
                                   rtol=1e-12, atol=0)
        np.testing.assert_allclose(np.asarray(batch.fuel_kg_s[b]), np.asarray(single.fuel_kg_s),
                                   rtol=1e-12, atol=0)
    # identical scenarios give identical rows
    same = jax.vmap(lambda _: run(jax.tree.map(lambda x: x[1], sched),
                                  jax.tree.map(lambda x: x[1], faults), keys[1]))(jnp.arange(2))
    np.testing.assert_array_equal(np.asarray(same.y_meas[0]), np.asarray(same.y_meas[1]))


def test_multiple_faults_at_once():
    f = mj.make_faults({"air_leak": (0.1, 1.0, 3.0), "speed_sensor": (0.1, 2.0, 3.0)})
    tr = mj.simulate_closed_loop(P, CTRL, jnp.full(40, 30.0), faults=f)
    act = np.asarray(tr.active)
    assert np.all(act[25:30, 0] == 0.1) and np.all(act[25:30, 4] == 0.1)
    assert np.all(np.asarray(tr.label[25:30]) == 1)  # the first active fault names the label


@pytest.mark.slow  # a reverse-mode compile of the closed loop (~30 s)
def test_grad_wrt_pid_gain_matches_finite_differences():
    a = STAIR[:50]

    def loss(kp):
        c = mj.Controller(TABLE, mj.PIDGains(kp=kp, ti=0.2, td=0.0))
        tr = mj.simulate_closed_loop(P, c, a)
        return jnp.mean((tr.y_meas[:, 3] - 14.7) ** 2)

    g = jax.grad(loss)(2e-5)
    h = 1e-9
    fd = (loss(2e-5 + h) - loss(2e-5 - h)) / (2 * h)
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-4)


@pytest.mark.slow
def test_gradients_through_the_stiff_solver_match_finite_differences():
    """Reverse and forward mode through `ExpRK4` (whose step depends on the parameters
    through the Jacobian diagonal too) after a 35° jump to wide-open throttle, against
    central differences; K_p and the throttle coefficient m_at1."""
    a = jnp.concatenate([jnp.full(5, 55.0), jnp.full(15, 90.0), jnp.full(10, 60.0)])

    def loss(theta):
        kp, m_at1 = theta
        c = mj.Controller(TABLE, mj.PIDGains(kp=kp, ti=0.2, td=0.0))
        tr = mj.simulate_closed_loop(mj.EngineParams(m_at1=m_at1), c, a)
        return jnp.mean((tr.y_meas[:, 3] - 14.7) ** 2) + jnp.mean(tr.y_meas[:, 1] ** 2)

    theta = jnp.asarray([2e-5, 5.9403])
    g = np.asarray(jax.grad(loss)(theta))
    j = np.asarray(jax.jacfwd(loss)(theta))
    np.testing.assert_allclose(g, j, rtol=1e-9)
    for i, h in enumerate((1e-9, 1e-5)):
        e = jnp.zeros(2).at[i].set(h)
        fd = (loss(theta + e) - loss(theta - e)) / (2 * h)
        np.testing.assert_allclose(g[i], float(fd), rtol=1e-5, err_msg=str(i))


def test_one_diverging_scenario_does_not_abort_the_batch():
    mags = jnp.array([0.0, -0.99, 0.1])
    faults = jax.vmap(lambda m: mj.FaultSet(jnp.zeros(6).at[5].set(m), jnp.full(6, 1.0),
                                            jnp.full(6, 9.0)))(mags)
    out = jax.vmap(lambda f: mj.simulate_closed_loop(P, CTRL, jnp.full(40, 25.0), faults=f))(
        faults)
    np.testing.assert_array_equal(np.asarray(out.ok), [True, False, True])


def test_tuned_gains_mask_the_afr_sensor_fault():
    gains, info = mj.tune_pid(P, TABLE)
    assert float(gains.kp) > 1e-6 and info["tau_s"] > 0 and info["K_afr_per_kg_s"] < 0
    f = mj.make_faults({"afr_sensor": (0.2, 5.0, 25.0)})
    a = jnp.full(250, 40.0)
    weak = mj.simulate_closed_loop(P, CTRL, a, faults=f)
    tuned = mj.simulate_closed_loop(P, mj.Controller(TABLE, gains), a, faults=f)
    # paper gains: the reading stays ~20 % lean; tuned: feedback pulls the reading back
    assert float(weak.y_meas[240, 3]) > 14.7 * 1.18
    assert abs(float(tuned.y_meas[240, 3]) - 14.7) < 0.05
    assert float(tuned.y_true[240, 3]) == pytest.approx(14.7 / 1.2, rel=0.01)


def test_closed_loop_bad_inputs():
    with pytest.raises(ValueError, match="PID gain kp must be finite"):
        mj.PIDGains(kp=float("nan"))
    with pytest.raises(ValueError, match="fault 'air_leak': window"):
        mj.simulate_closed_loop(P, CTRL, jnp.full(10, 30.0),
                                faults=mj.make_faults({"air_leak": (0.1, 5.0, 6.0)}))
    with pytest.raises(ValueError, match="equal length"):
        mj.simulate_closed_loop(P, CTRL, jnp.full(10, 30.0), fuel_offset_kg_s=jnp.zeros(9))
    with pytest.raises(ValueError, match="start='cold' is not one of"):
        mj.simulate_closed_loop(P, CTRL, jnp.full(10, 30.0), start="cold")
    with pytest.raises(ValueError, match="throttle_deg"):
        mj.simulate_closed_loop(P, CTRL, jnp.full(10, 12.0))


@pytest.mark.slow  # two closed-loop compiles (float32 and float64)
def test_float32_closed_loop_runs_and_agrees_with_float64():
    """float32 (the default without x64) must not report failure: the steady start
    relaxes its tolerances to what float32 can meet."""
    p32 = jax.tree.map(lambda x: x.astype(jnp.float32), P)
    t32 = mj.calibrate_feedforward(p32)
    assert t32.fuel_kg_s.dtype == jnp.float32
    a = jnp.asarray(STAIR[:60], jnp.float32)
    g32 = jax.tree.map(lambda x: x.astype(jnp.float32), mj.PAPER_GAINS)  # x64 is on here
    tr32 = mj.simulate_closed_loop(p32, mj.Controller(t32, g32), a)
    tr64 = mj.simulate_closed_loop(P, CTRL, STAIR[:60])
    assert bool(tr32.ok) and tr32.y_meas.dtype == jnp.float32
    rel = np.max(np.abs(np.asarray(tr32.y_meas, float) - np.asarray(tr64.y_meas))
                 / np.asarray(tr64.y_meas))
    assert rel < 2e-3, rel
