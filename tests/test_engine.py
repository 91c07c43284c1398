"""The engine against docs/engine.md: steady states (sections 5, 8), the open-loop step
(section 7), an independent SciPy reference, fast vs accurate, jit/vmap/grad."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import mvem_jax as mj
from fdi.commands.bench._numpy_mvem import rhs as ref_rhs
from fdi.commands.bench._numpy_mvem import rhs_scalar as ref_rhs_scalar

P = mj.EngineParams()

# docs/engine.md section 5: alpha, n [rpm], p_i [bar], fuel [kg/s] (AFR 14.7)
SECTION5 = [
    (20, 2203.7, 0.4149, 0.0006227), (25, 3171.1, 0.5917, 0.0013591),
    (30, 3745.5, 0.7295, 0.0020315), (35, 4083.9, 0.8272, 0.0025447),
    (40, 4278.3, 0.8914, 0.0028927), (45, 4390.1, 0.9320, 0.0031155),
    (50, 4456.1, 0.9575, 0.0032563), (55, 4496.6, 0.9738, 0.0033464),
    (60, 4522.3, 0.9845, 0.0034055),
]
# docs/engine.md section 8: measured signatures at 40 deg with the Table-2 fuel.
SECTION8 = {
    None: (4279.3, 0.8913, 293.00, 14.692),
    "speed_sensor": (4707.2, 0.8913, 293.00, 14.692),
    "pressure_sensor": (4279.3, 1.0250, 293.00, 14.692),
    "temperature_sensor": (4279.3, 0.8913, 322.30, 14.692),
    "afr_sensor": (4279.3, 0.8913, 293.00, 17.630),
    "air_leak": (4258.0, 0.8759, 301.62, 13.934),
    "injector": (4045.1, 0.9025, 293.00, 16.561),
}


def _vf_norm(ss, throttle, fuel, active):
    d = mj.vector_field(0.0, ss.state, (P, mj.Inputs(throttle, fuel), active, mj.ModelOptions()))
    return max(abs(float(x)) for x in jax.tree.leaves(d))


@pytest.mark.parametrize("alpha,n_rpm,p_i,fuel", SECTION5)
def test_steady_state_section5(alpha, n_rpm, p_i, fuel):
    ss = mj.steady_state(P, float(alpha), afr=14.7)
    assert bool(ss.success)
    assert abs(1000 * float(ss.state.n) - n_rpm) <= 0.05 + 1e-9
    assert abs(float(ss.state.p_i) - p_i) <= 5e-5 + 1e-12
    assert abs(float(ss.state.T_i) - 293.0) < 1e-6
    assert abs(float(ss.fuel_kg_s) - fuel) <= 5e-8
    assert _vf_norm(ss, float(alpha), ss.fuel_kg_s, jnp.zeros(6)) < 1e-8
    # the AFR-target solve agrees with the fuel-given solve at that fuel
    ss2 = mj.steady_state(P, float(alpha), ss.fuel_kg_s)
    assert abs(float(ss2.state.n - ss.state.n)) < 1e-9


@pytest.mark.parametrize("fault", list(SECTION8))
def test_fault_signatures_section8(fault):
    active = mj.make_faults({fault: mj.PAPER_MAGNITUDES[fault]} if fault else {}).magnitude
    ss = mj.steady_state(P, 40.0, 0.0028948, active=active)
    y = mj.measure(mj.true_outputs(P, ss.state, mj.Inputs(40.0, 0.0028948), active,
                                   mj.ModelOptions()), active)
    expected = SECTION8[fault]
    tol = (0.05, 5e-5, 5e-3, 5e-4)
    for i in range(4):
        assert abs(float(y[i]) - expected[i]) <= tol[i] + 1e-9, (fault, i, float(y[i]))
    assert _vf_norm(ss, 40.0, 0.0028948, active) < 1e-8


def test_vector_field_against_independent_numpy():
    rng = np.random.default_rng(0)
    for _ in range(20):
        y = np.array([rng.uniform(0.3, 0.99), rng.uniform(280, 320), rng.uniform(1.5, 5.0),
                      rng.uniform(1e-4, 2e-3), rng.uniform(0.8, 1.2), rng.uniform(5e-4, 3e-3),
                      rng.uniform(0.8, 1.2)])
        a, u = rng.uniform(18, 70), rng.uniform(4e-4, 3.5e-3)
        leak, inj = rng.uniform(0, 0.2), rng.uniform(-0.2, 0.2)
        active = jnp.array([0, 0, 0, 0, leak, inj])
        d = mj.vector_field(0.0, mj.EngineState(*map(jnp.asarray, y)),
                            (P, mj.Inputs(a, u), active, mj.ModelOptions()))
        ref, _ = ref_rhs(y, a, u, leak, inj)
        got = np.array([float(x) for x in (d.p_i, d.T_i, d.n, d.m_ff, d.lam_s, d.m_f_d, d.lam_d)])
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-14)


def _step_trace(dt, t_end=4.0):
    n = int(round(t_end / dt)) + 1
    t = dt * np.arange(n)
    a = np.where(t >= 1.0 - 1e-9, 25.0, 20.0)
    u = np.where(t >= 1.0 - 1e-9, 0.0013630, 0.0006288)
    return t, a, u


def test_open_loop_step_section7():
    """The 20->25 deg step of docs/engine.md section 7 (exact delays there, lag here): within the
    lag-versus-exact differences listed (7 rpm, 5e-4 bar, 0.06 K, 0.03 AFR)."""
    t, a, u = _step_trace(0.05)
    tr = mj.simulate(P, a, u, dt=0.05, integrator=mj.ACCURATE)
    assert bool(tr.ok)
    table = {1.00: (2211.0, 0.4138, 293.00, None), 1.05: (2216.0, 0.6412, 320.11, 12.233),
             1.20: (2324.3, 0.7260, 295.75, 14.734), 2.00: (2785.1, 0.6459, 292.46, 14.306),
             4.00: (3124.4, 0.5979, 292.94, 14.618)}
    for tk, (n_rpm, p_i, T_i, afr) in table.items():
        k = int(round(tk / 0.05))
        assert abs(float(tr.y_true[k, 0]) - n_rpm) <= 7.0
        assert abs(float(tr.y_true[k, 1]) - p_i) <= 5e-4 + 5e-5
        assert abs(float(tr.y_true[k, 2]) - T_i) <= 0.06 + 5e-3
        if afr is not None:
            assert abs(float(tr.afr_instant[k]) - afr) <= 0.03 + 5e-4


def test_accurate_path_against_scipy_reference():
    """Tight LSODA solve of the independent NumPy model, one call per held sample."""
    t, a, u = _step_trace(0.1, 3.0)
    tr = mj.simulate(P, a, u, dt=0.1, integrator=mj.ACCURATE)
    y = np.array([float(getattr(tr.state, f)[0]) for f in
                  ("p_i", "T_i", "n", "m_ff", "lam_s", "m_f_d", "lam_d")])
    for k in range(len(t) - 1):
        np.testing.assert_allclose(
            [float(tr.state.p_i[k]), float(tr.state.T_i[k]), 1000 * float(tr.state.n[k]),
             14.67 * float(tr.state.lam_s[k])],
            [y[0], y[1], 1000 * y[2], 14.67 * y[4]], rtol=2e-7)
        sol = solve_ivp(lambda _, s: ref_rhs_scalar(s, a[k], u[k]), (t[k], t[k + 1]), y,
                        method="LSODA", rtol=1e-11, atol=1e-13)
        y = sol.y[:, -1]


def _ras(n, seed=3):
    rng = np.random.default_rng(seed)
    levels = rng.uniform(20, 60, size=n // 10 + 1)
    a = np.repeat(levels, 10)[:n]
    table = mj.calibrate_feedforward(P)
    return a, np.asarray(table(jnp.asarray(a)))


# slow: the default run checks the contract in test_solver (35-degree jump to WOT) and
# test_batched (against the adaptive reference, both dtypes)
@pytest.mark.slow
def test_fast_path_matches_accurate_1e4():
    a, u = _ras(200)
    acc = mj.simulate(P, a, u, integrator=mj.ACCURATE)
    # the documented finer setting (Integrator docstring): 40 ExpRK4 steps per sample
    fine = mj.Integrator(steps_per_second=400, grading=1.05)
    fast = mj.simulate(P, a, u, integrator=fine)
    assert bool(acc.ok) and bool(fast.ok)
    rel = np.max(np.abs(np.asarray(fast.y_meas - acc.y_meas)) / np.abs(np.asarray(acc.y_meas)))
    assert rel < 1e-4, rel
    # also through the adiabatic form and without delays
    for opts in (mj.ModelOptions(pressure_form="adiabatic"), mj.ModelOptions(delay_mode="none")):
        acc = mj.simulate(P, a[:80], u[:80], options=opts, integrator=mj.ACCURATE)
        fast = mj.simulate(P, a[:80], u[:80], options=opts, integrator=fine)
        rel = np.max(np.abs(np.asarray(fast.y_meas - acc.y_meas) / np.asarray(acc.y_meas)))
        assert rel < 1e-4, (opts, rel)


def test_rows_inputs_and_start():
    a, u = _ras(30)
    tr = mj.simulate(P, a, u, dt=0.1)
    np.testing.assert_allclose(np.asarray(tr.time_s), 0.1 * np.arange(30), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(tr.throttle_deg), a)
    ss = mj.steady_state(P, a[0], u[0])
    assert abs(float(tr.state.n[0] - ss.state.n)) < 1e-12  # row 0 = the steady start
    assert np.all(np.asarray(tr.label) == 0)


@pytest.mark.slow  # its own jit(vmap) compile; the default run vmaps the closed loop in test_solver
def test_jit_vmap_over_traces_and_faults():
    """One `jit(vmap)` over traces and faults together: the row with the plain run's
    inputs and a zero fault equals the plain run; a leak row lowers the pressure."""
    a, u = _ras(40)
    single = mj.simulate(P, a, u)
    batch_a = jnp.stack([a, a[::-1], a])
    batch_u = jnp.stack([u, u[::-1], u])
    faults = jax.vmap(lambda m: mj.FaultSet(jnp.zeros(6).at[4].set(m), jnp.full(6, 1.0),
                                            jnp.full(6, 3.0)))(jnp.array([0.0, 0.0, 0.1]))
    out = jax.jit(jax.vmap(lambda x, y, f: mj.simulate(P, x, y, faults=f)))(batch_a, batch_u,
                                                                          faults)
    np.testing.assert_allclose(np.asarray(out.y_meas[0]), np.asarray(single.y_meas), rtol=1e-12)
    assert not np.allclose(np.asarray(out.y_meas[1]), np.asarray(single.y_meas))
    assert np.all(np.asarray(out.label[2, 10:30]) == 5) and np.all(out.label[2, :10] == 0)
    assert np.all(np.asarray(out.label[:2]) == 0)
    assert float(out.y_true[2, 25, 1]) < float(out.y_true[0, 25, 1])  # a leak lowers p_i


def test_sensor_faults_and_noise():
    a, u = _ras(30)
    f = mj.make_faults({"speed_sensor": (0.1, 1.0, 2.0)})
    tr = mj.simulate(P, a, u, faults=f)
    ratio = np.asarray(tr.y_meas[:, 0] / tr.y_true[:, 0])
    np.testing.assert_allclose(ratio[10:20], 1.1, rtol=1e-12)
    np.testing.assert_allclose(np.r_[ratio[:10], ratio[20:]], 1.0, rtol=1e-12)
    n1 = mj.simulate(P, a, u, noise=0.01, key=jax.random.key(1))
    n2 = mj.simulate(P, a, u, noise=0.01, key=jax.random.key(1))
    np.testing.assert_array_equal(np.asarray(n1.y_meas), np.asarray(n2.y_meas))
    rel = np.asarray(n1.y_meas / n1.y_true - 1)
    assert 0.005 < rel.std() < 0.015
    # noise acts on the sensors only: the engine's own outputs equal a noise-free run's
    # (to the rounding of two programs compiled apart; the noise is 1e-2)
    clean = mj.simulate(P, a, u)
    np.testing.assert_allclose(np.asarray(n1.y_true), np.asarray(clean.y_true), rtol=1e-14)
    assert np.all(np.asarray(n1.y_meas) != np.asarray(clean.y_meas))
    # and the relative errors are N(0, 0.01²) draws: the eps of a second key are independent
    n3 = mj.simulate(P, a, u, noise=0.01, key=jax.random.key(2))
    e1 = rel.ravel() / 0.01
    e3 = np.asarray(n3.y_meas / n3.y_true - 1).ravel() / 0.01
    assert abs(np.corrcoef(e1, e3)[0, 1]) < 4 / np.sqrt(e1.size)


@pytest.mark.slow  # a reverse-mode compile of the solve and the steady start
def test_grad_wrt_parameter_matches_finite_differences():
    a, u = _ras(20)

    def speed_at_end(k_b):
        p = mj.replace_params(P, k_b=k_b)
        return mj.simulate(p, a, u, y0=mj.steady_state(P, a[0], u[0]).state).y_true[-1, 0]

    g = jax.grad(speed_at_end)(0.47)
    h = 1e-6
    fd = (speed_at_end(0.47 + h) - speed_at_end(0.47 - h)) / (2 * h)
    assert np.isfinite(float(g))
    np.testing.assert_allclose(float(g), float(fd), rtol=1e-5)


@pytest.mark.slow  # a second derivative compile of the solve
def test_forward_mode_through_the_steady_start_matches_finite_differences():
    """Forward mode through the steady start (implicit differentiation of the root)."""
    a, u = _ras(20)
    h = 1e-6
    g2 = jax.jacfwd(lambda kb: mj.simulate(mj.replace_params(P, k_b=kb), a, u).y_true[-1, 0])(0.47)
    fd2 = (mj.simulate(mj.replace_params(P, k_b=0.47 + h), a, u).y_true[-1, 0]
           - mj.simulate(mj.replace_params(P, k_b=0.47 - h), a, u).y_true[-1, 0]) / (2 * h)
    np.testing.assert_allclose(float(g2), float(fd2), rtol=1e-5)


def test_no_retrace_for_new_parameter_values(monkeypatch):
    import mvem_jax._simulate as sim

    calls = []
    orig = sim.observe
    monkeypatch.setattr(sim, "observe", lambda *a, **k: (calls.append(1), orig(*a, **k))[1])
    a, u = _ras(12, seed=9)
    mj.simulate(mj.replace_params(P, k_b=0.4), a, u)
    traced = len(calls)
    assert traced >= 1
    for kb in (0.45, 0.5):
        mj.simulate(mj.replace_params(P, k_b=kb), a * 1.01, u)
    assert len(calls) == traced
