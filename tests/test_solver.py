"""`ExpRK4` (exponential RK4 with a diagonal linear part) and the default `Integrator`:
φ-functions against quadrature, fourth-order convergence on a smooth problem against
SciPy, exactness on linear diagonal problems, the MVEM's Jacobian diagonal against
`jax.jacfwd`, and the accuracy contract (1e-3 of the adaptive
path on every output) on the stiff cases, in float32 and float64."""

import math

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

import mvem_jax as mj
from mvem_jax._expint import ExpRK4, phi_functions
from mvem_jax._jacobian import jacobian_diagonal

P = mj.EngineParams()
CTRL = mj.default_controller(P)


def _cast(tree, dtype):
    return jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


@pytest.mark.parametrize("dtype,rtol,atol", [(jnp.float64, 1e-12, 1e-15),
                                             (jnp.float32, 2e-6, 1e-7)])
def test_phi_functions_against_quadrature(dtype, rtol, atol):
    """φ_k(z) = 1/(k−1)!·∫₀¹ e^{(1−θ)z} θ^{k−1} dθ, by SciPy's quad."""
    zs = np.array([-2e4, -300.0, -17.0, -1.0, -0.5001, -0.4999, -0.1, -1e-4, 0.0, 1e-6,
                   0.3, 0.7, 2.0])
    got = [np.asarray(x, np.float64) for x in phi_functions(jnp.asarray(zs, dtype))]
    for i, z in enumerate(zs):
        ref = [math.exp(z)] + [
            quad(lambda th, k=k: math.exp((1 - th) * z) * th ** (k - 1), 0, 1,
                 epsabs=0, epsrel=1e-13, limit=400,
                 points=[1 - 30 / abs(z)] if abs(z) > 30 else None)[0]
            / math.factorial(k - 1)
            for k in (1, 2, 3)]
        for k in range(4):
            np.testing.assert_allclose(got[k][i], ref[k], rtol=rtol, atol=atol,
                                       err_msg=f"phi_{k}({z})")
    # finite gradients at and around z = 0 (the closed forms' 0/0 is never taken)
    g = jax.vmap(jax.grad(lambda z: sum(phi_functions(z))))(jnp.asarray([0.0, 1e-3, -3.0]))
    assert np.all(np.isfinite(np.asarray(g)))
    # d/dz Σφ_k at 0 = 1 + 1/2 + 1/6 + 1/24
    assert float(g[0]) == pytest.approx(1 + 1 / 2 + 1 / 6 + 1 / 24, rel=1e-12)


def _smooth_vf(t, y, args):
    # A nonlinear, non-autonomous, coupled problem with a state-dependent diagonal.
    y1, y2 = y
    return jnp.stack([-(1.0 + y1**2) * y1 + y2 + 0.3 * jnp.sin(t),
                      -3.0 * y2 + 0.5 * y1**2])


def _smooth_diag(t, y, args):
    return jnp.stack([-(1.0 + 3.0 * y[0] ** 2), -3.0 + 0.0 * y[1]])


def _solve(solver, n, t1=2.0, y0=(1.2, -0.4)):
    sol = dfx.diffeqsolve(dfx.ODETerm(_smooth_vf), solver, 0.0, t1, t1 / n,
                          jnp.asarray(y0), stepsize_controller=dfx.ConstantStepSize(),
                          max_steps=n + 1)
    return np.asarray(sol.ys[-1])


@pytest.mark.slow  # six step counts, each its own compile
def test_fourth_order_on_a_smooth_problem():
    ref = solve_ivp(lambda t, y: np.asarray(_smooth_vf(t, jnp.asarray(y), None)), (0, 2.0),
                    [1.2, -0.4], method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]
    ns = (16, 32, 64, 128, 256)
    err = [np.max(np.abs(_solve(ExpRK4(_smooth_diag), n) - ref)) for n in ns]
    orders = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    # fourth order once h is small (pre-asymptotically ~3: the diagonal varies with y)
    assert np.all(orders > 3.0) and np.all(orders[-2:] > 3.8), (err, orders)
    assert err[-1] < 1e-10


def _numpy_rk4(n, t1=2.0, y0=(1.2, -0.4)):
    f = lambda t, y: np.asarray(_smooth_vf(t, jnp.asarray(y), None))
    h, y = t1 / n, np.asarray(y0, float)
    for i in range(n):
        t = i * h
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def test_zero_diagonal_is_the_classical_rk4():
    zero = lambda t, y, args: jnp.zeros_like(y)
    for n in (5, 17):
        np.testing.assert_allclose(_solve(ExpRK4(zero), n), _numpy_rk4(n), rtol=1e-13,
                                   atol=1e-15)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_exact_on_stiff_linear_diagonal_problems(dtype):
    """y' = L·y + c with the exact diagonal: one step of any length is exact, even at
    h·L = −1e4 where an explicit step explodes."""
    lam = jnp.asarray([-1e4, -50.0, -0.3, 0.0], dtype)
    c = jnp.asarray([2e3, 1.0, -0.2, 0.7], dtype)
    y0 = jnp.asarray([0.1, 2.0, 1.0, -1.0], dtype)
    term = dfx.ODETerm(lambda t, y, args: lam * y + c)
    solver = ExpRK4(lambda t, y, args: lam + 0.0 * y)
    h = 1.0
    y1 = solver.step(term, 0.0, h, y0, None, None, False)[0]
    lam64, c64, y064 = (np.asarray(x, np.float64) for x in (lam, c, y0))
    with np.errstate(divide="ignore", invalid="ignore"):
        exact = np.where(lam64 == 0, y064 + c64 * h,
                         np.exp(lam64 * h) * (y064 + c64 / lam64) - c64 / lam64)
    tol = 1e-12 if dtype == jnp.float64 else 1e-6
    np.testing.assert_allclose(np.asarray(y1, np.float64), exact, rtol=tol, atol=tol)


@pytest.mark.parametrize("options", [mj.ModelOptions(), mj.ModelOptions(
    pressure_form="adiabatic", delay_mode="none")])
def test_mvem_jacobian_diagonal_against_jacfwd(options):
    leak = jnp.zeros(6).at[mj.fault_index("air_leak")].set(0.1)
    for a in (20.0, 35.0, 60.0, 90.0):
        fuel = CTRL.table(jnp.asarray(a))
        y = mj.steady_state(P, a, fuel, options=options).state
        y = mj.EngineState(y.p_i * 0.97, y.T_i + 3.0, y.n, y.m_ff, y.lam_s, y.m_f_d, y.lam_d)
        args = (P, mj.Inputs(a, 1.1 * fuel), leak, options)
        leaves, tdef = jax.tree.flatten(y)
        f = lambda v: jnp.stack(jax.tree.leaves(
            mj.vector_field(0.0, jax.tree.unflatten(tdef, list(v)), args)))
        ref = np.diag(np.asarray(jax.jacfwd(f)(jnp.stack(leaves)))).copy()
        got = np.asarray(jax.tree.leaves(jacobian_diagonal(0.0, y, args)))
        ref[2] = 0.0  # the speed entry is left at 0 by design
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12, err_msg=str(a))


# ------------------------------------------------------------ the accuracy contract


def _stiff_cases(n=60):
    """One-sample and held throttle jumps of 35° (25↔60, 55↔90, 20↔55), 20→15°, a
    constant 90°, 90°↔55° and a 20° → 84.8° tip-in; fuel excitation; a fault switching
    on and off."""
    traces = []
    for lo, hi in ((25, 60), (55, 90), (20, 55)):
        a = np.full(n, float(lo))
        a[10] = hi  # one sample
        a[20:30] = hi  # held
        a[40] = hi
        traces.append(a)
    a = np.full(n, 20.0)
    a[10] = 15.0
    a[20:40] = 15.0
    traces.append(a)
    traces.append(np.full(n, 90.0))
    a = np.full(n, 90.0)
    a[15:35] = 55.0
    traces.append(a)
    a = np.full(n, 20.0)  # a tip-in from part load to wide-open throttle, held
    a[6:] = 84.8
    traces.append(a)
    th = jnp.asarray(np.stack(traces))
    off = jnp.zeros_like(th).at[:, 5:8].set(2e-4)
    b = th.shape[0]
    mag = np.zeros((b, 6))
    for i, (k, m) in enumerate(((4, 0.1), (5, -0.15), (1, 0.1), (3, -0.1))):
        mag[i, k] = m
    faults = mj.FaultSet(jnp.asarray(mag), jnp.full((b, 6), 1.5), jnp.full((b, 6), 4.5))
    return th, off, faults


def _run(integrator, params, ctrl, th, off, faults):
    return jax.jit(jax.vmap(lambda a, o, f: mj.simulate_closed_loop(
        params, ctrl, a, fuel_offset_kg_s=o, faults=f, integrator=integrator)))(
        th, off, faults)


@pytest.fixture(scope="module")
def stiff_reference():
    th, off, faults = _stiff_cases()
    acc = _run(mj.ACCURATE, P, CTRL, th, off, faults)
    assert np.all(np.asarray(acc.ok))
    return (th, off, faults), acc


def _worst(out, acc):
    worst = {}
    for name in ("y_meas", "y_true", "fuel_kg_s", "afr_instant"):
        a = np.asarray(getattr(out, name), np.float64)
        r = np.asarray(getattr(acc, name))
        worst[name] = float(np.max(np.abs(a - r) / np.abs(r)))
    return worst


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_default_integrator_meets_the_contract_on_stiff_cases(stiff_reference, dtype):
    (th, off, faults), acc = stiff_reference
    assert mj.Integrator().method == "fast" and mj.Integrator().substeps(0.1) == 12
    out = _run(mj.Integrator(), _cast(P, dtype), _cast(CTRL, dtype), th.astype(dtype),
               off.astype(dtype), _cast(faults, dtype))
    assert out.y_meas.dtype == dtype and np.all(np.asarray(out.ok))
    worst = _worst(out, acc)
    assert max(worst.values()) < 1e-3, worst
    # and the batched kernel takes the same steps: the same numbers to rounding, measured
    # against each output's largest magnitude in the run. Not elementwise: in the held
    # 20->15 degree case (fault on) the AFR passes through zero (0.077 at sample 26), where a
    # relative error is rounding divided by ~0; the difference there has the same size in
    # ulps in float64 (910 eps relative, 2e-13) as in float32 (690 eps), so it is rounding
    # and no difference in the computation. Against the output's magnitude the two paths
    # agree to ~60 eps (temperature) in both precisions.
    batch = mj.simulate_closed_loop_batch(_cast(P, dtype), _cast(CTRL, dtype),
                                          th.astype(dtype), fuel_offset_kg_s=off.astype(dtype),
                                          faults=_cast(faults, dtype))
    ref = np.asarray(out.y_meas, np.float64)
    scale = np.max(np.abs(ref), axis=(0, 1))  # per output
    np.testing.assert_allclose(np.asarray(batch.y_meas, np.float64) / scale, ref / scale,
                               rtol=0, atol=1e-12 if dtype == jnp.float64 else 2e-5)


@pytest.mark.slow
def test_equal_steps_miss_the_contract_that_graded_steps_meet(stiff_reference):
    """The grading matters: 10 equal steps are not enough after a jump to 90°; and the
    classical RK4 with 40 steps is unstable at a constant 90° (h·∂ṗ/∂p ≈ −4.7)."""
    (th, off, faults), acc = stiff_reference
    out = _run(mj.Integrator(grading=1.0), P, CTRL, th, off, faults)
    assert max(_worst(out, acc).values()) > 1e-3
    one = lambda tr, i: jax.tree.map(lambda x: x[i:i + 1], tr)
    rk4 = _run(mj.Integrator(method="rk4"), P, CTRL, th[4:5], off[4:5], one(faults, 4))
    assert max(_worst(rk4, one(acc, 4)).values()) > 1e-2


def test_contract_after_jumps_to_wide_open_throttle():
    """Default run's stiff check (the full set, with the per-scenario path, is marked
    slow): the float32 batched kernel against the adaptive float64 path, 55° → 90° for one
    sample and held, and a tip-in from part load, 20° → 84.8° held at about 2200 rpm, where
    the pressure settles just below ambient (with the exact Jacobian diagonal in the
    exponential step, `KINK_MARGIN` 0, the fast path carried it to 1.7 bar, off by 0.68;
    with 10 steps per sample it is off by 2.3e-3)."""
    n = 25
    a = np.full((2, n), 55.0)
    a[0, 5] = 90.0
    a[0, 12:] = 90.0
    a[1] = 20.0
    a[1, 6:] = 84.8
    th = jnp.asarray(a)
    off = jnp.zeros_like(th).at[0, 3:5].set(2e-4)
    acc = jax.jit(jax.vmap(lambda a, o: mj.simulate_closed_loop(
        P, CTRL, a, fuel_offset_kg_s=o, integrator=mj.ACCURATE)))(th, off)
    assert np.all(np.asarray(acc.ok))
    assert 1.0 < float(acc.state.p_i[1, -1]) < float(P.p_a)  # just below ambient
    f32 = jnp.float32
    out = mj.simulate_closed_loop_batch(_cast(P, f32), _cast(CTRL, f32), th.astype(f32),
                                        fuel_offset_kg_s=off.astype(f32))
    assert np.all(np.asarray(out.ok))
    worst = _worst(out, acc)
    assert max(worst.values()) < 1e-3, worst


def test_integrator_configuration():
    assert mj.Integrator(method="rk4").substeps(0.1) == 40
    steps = mj.Integrator().step_sizes(0.1)
    assert len(steps) == 12 and sum(steps) == pytest.approx(0.1, rel=1e-14)
    np.testing.assert_allclose(np.array(steps[1:]) / np.array(steps[:-1]), 1.2, rtol=1e-12)
    assert set(mj.Integrator(method="rk4").step_sizes(0.1)) == {0.1 / 40}
    assert isinstance(mj.Integrator().solver(), ExpRK4)
    assert isinstance(mj.Integrator(method="rk4").solver(), mj.FusedRK4)
    with pytest.raises(ValueError, match="adaptive"):
        mj.ACCURATE.solver()
    with pytest.raises(ValueError, match="method"):
        mj.Integrator(method="exp")
    with pytest.raises(ValueError, match="steps_per_second"):
        mj.Integrator(steps_per_second=0)
    with pytest.raises(ValueError, match="grading"):
        mj.Integrator(grading=0.0)
