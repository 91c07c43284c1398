"""Plant variants (`mvem_jax.Plant`): each departure against an independent reference,
the nominal plant unchanged, mixed batches equal to per-scenario runs, bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

import mvem_jax as mj
from mvem_jax._jacobian import jacobian_diagonal
from mvem_jax._plant import (
    HENDRICKS_FILM_TAU,
    HENDRICKS_FILM_X,
    apply_plant,
    check_plant,
    film_map_coefficients,
    plant_chain,
    plant_flags,
)
from mvem_jax._plant_physics import film_fraction, film_time
from mvem_jax._plant_sensors import chain_read, chain_start, drift_draws, noise_draws

P = mj.EngineParams()
DT = 0.1


# ------------------------------------------------------------------ fuel-film law


def test_film_map_is_anchored_hendricks():
    """The default coefficients are the anchored map; at the anchor the map is the
    model's constant film, elsewhere it has Hendricks' slopes (numpy re-implementation)."""
    x, tau = film_map_coefficients(P, 30.0)
    np.testing.assert_allclose(HENDRICKS_FILM_X, x, rtol=1e-12)
    np.testing.assert_allclose(HENDRICKS_FILM_TAU, tau, rtol=1e-12)
    ss = mj.steady_state(P, 30.0, afr=14.7)
    p0, n0 = float(ss.state.p_i), float(ss.state.n)
    phys = mj.Plant(film_weight=1.0)
    opts, _ = apply_plant(phys, mj.ModelOptions(), None, DT, jnp.float64)
    x_model = 0.1 + 0.00889 * 30.0
    np.testing.assert_allclose(film_fraction(P, opts.physics, 30.0, p0, n0), x_model,
                               rtol=1e-12)
    np.testing.assert_allclose(film_time(P, opts.physics, p0, n0), 0.263, rtol=1e-12)

    def hendricks(p, n):  # the regressions as quoted, 1.1 L engine (n krpm, p bar)
        X = -0.277 * p - 0.055 * n + 0.68
        tau = 1.35 * (-0.672 * n + 1.68) * (p - 0.825) ** 2 + (-0.06 * n + 0.15) + 0.56
        return X, tau

    X0, T0 = hendricks(p0, n0)
    for p, n in ((0.42, 2.2), (0.95, 4.45), (0.6, 3.0)):
        X, T = hendricks(p, n)
        np.testing.assert_allclose(film_fraction(P, opts.physics, 30.0, p, n),
                                   X - X0 + x_model, rtol=1e-12)
        np.testing.assert_allclose(film_time(P, opts.physics, p, n), 0.263 * T / T0,
                                   rtol=1e-12)


def _state(p_i=0.6, T_i=300.0, n=3.2, m_ff=8e-4, lam_s=1.01, m_f_d=1.4e-3, lam_d=0.99):
    return mj.EngineState(*(jnp.asarray(v) for v in (p_i, T_i, n, m_ff, lam_s, m_f_d, lam_d)))


def test_film_map_without_slopes_is_the_constant_model():
    """A map with zero slopes is the model with X and τ_f constant: the vector fields
    agree; film_weight 0 is the model exactly."""
    y, u = _state(), mj.Inputs(27.0, 1.6e-3)
    active = jnp.zeros(6)
    flat = mj.Plant(film_weight=1.0, film_x=(0.37, 0.0, 0.0), film_tau=(0, 0, 0, 0, 0, 0, 1.3))
    opts, _ = apply_plant(flat, mj.ModelOptions(), None, DT, jnp.float64)
    const = mj.replace_params(P, x_film=(0.37, 0.0), tau_f=0.263 * 1.3)
    vf = jax.jit(mj.vector_field)
    a = vf(0.0, y, (P, u, active, opts))
    b = vf(0.0, y, (const, u, active, mj.ModelOptions()))
    for fa, fb in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(fa, fb, rtol=1e-13)
    zero = mj.ModelOptions(physics=mj.PlantPhysics(jnp.asarray(0.0), jnp.asarray(HENDRICKS_FILM_X),
                                                   jnp.asarray(HENDRICKS_FILM_TAU)))
    a = vf(0.0, y, (P, u, active, zero))
    b = vf(0.0, y, (P, u, active, mj.ModelOptions()))
    assert all(np.array_equal(fa, fb) for fa, fb in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.parametrize("adiabatic", [False, True])
def test_jacobian_diagonal_with_physics(adiabatic):
    """The closed-form diagonal (`ExpRK4`) with a film map and a per-scenario pressure
    form against jacfwd."""
    opts = mj.ModelOptions(physics=mj.PlantPhysics(
        jnp.asarray(1.0), jnp.asarray(HENDRICKS_FILM_X), jnp.asarray(HENDRICKS_FILM_TAU),
        jnp.asarray(adiabatic)))
    y, u = _state(), mj.Inputs(27.0, 1.6e-3)
    args = (P, u, jnp.zeros(6).at[4].set(0.05), opts)
    d = jax.jit(jacobian_diagonal)(0.0, y, args)
    flat = lambda v: jnp.stack(jax.tree.leaves(mj.vector_field(0.0, mj.EngineState(*v), args)))
    J = jax.jit(jax.jacfwd(flat))(jnp.stack(jax.tree.leaves(y)))
    for i, name in enumerate(("p_i", "T_i", "m_ff", "lam_s", "m_f_d", "lam_d")):
        k = ("p_i", "T_i", "n", "m_ff", "lam_s", "m_f_d", "lam_d").index(name)
        np.testing.assert_allclose(getattr(d, name), J[k, k], rtol=1e-10, err_msg=name)


@pytest.mark.slow
def test_steady_state_with_film_map():
    """The film does not move a steady state (ṁ_f = ṁ_fi whatever X): the plant's steady
    state has the model's (p_i, T_i, n), its film at the map's equilibrium, and the whole
    vector field at rest."""
    plant = mj.make_plant("fuel_film_map")
    opts, _ = apply_plant(plant, mj.ModelOptions(), None, DT, jnp.float64)
    a = mj.steady_state(P, 45.0, afr=14.7, options=opts)
    b = mj.steady_state(P, 45.0, afr=14.7)
    for name in ("p_i", "T_i", "n"):
        np.testing.assert_allclose(getattr(a.state, name), getattr(b.state, name), rtol=1e-9)
    x = film_fraction(P, opts.physics, 45.0, a.state.p_i, a.state.n)
    assert abs(float(x) - float(0.1 + 0.00889 * 45)) > 0.05  # the map differs here
    np.testing.assert_allclose(a.state.m_ff, x * a.fuel_kg_s, rtol=1e-12)
    d = mj.vector_field(0.0, a.state, (P, mj.Inputs(45.0, a.fuel_kg_s), jnp.zeros(6), opts))
    assert max(abs(float(v)) for v in jax.tree.leaves(d)) < 1e-7


# ------------------------------------------------------------------ sensors


def _chain(plant, sensors=None):
    flags = plant_flags(plant, DT)
    return plant_chain(plant, flags, sensors, DT)


def _read(chain, y_true, active, noise, key):
    """The chain over a (N, 4) true-output trace, keyed as the simulators key it."""
    state = chain_start(chain, y_true[0], y_true.dtype)

    def body(state, xs):
        k, y, act = xs
        eps = None if key is None else noise_draws(key, k, y.dtype)
        eta = drift_draws(key, k, y.dtype) if key is not None and chain.walk else None
        return chain_read(chain, state, y, act, jnp.asarray(noise), eps, eta, k)[::-1]

    n = y_true.shape[0]
    return jax.lax.scan(body, state, (jnp.arange(n), y_true, active))[1]


def test_ar1_noise_statistics():
    """Lag-1 autocorrelation φ and variance 1 of the coloured noise from a long draw
    (4σ of the estimators' standard errors)."""
    phi = np.array([0.0, 0.5, 0.8, 0.95])
    n = 40_000
    chain = _chain(mj.Plant(noise_ar=phi))
    e = np.asarray(_read(chain, jnp.ones((n, 4)), jnp.zeros((n, 6)), 1.0, jax.random.key(3))) - 1
    for i, f in enumerate(phi):
        x = e[:, i]
        r1 = np.corrcoef(x[:-1], x[1:])[0, 1]
        se_r = np.sqrt((1 - f**2) / n)
        se_var = np.sqrt(2 * (1 + f**2) / (1 - f**2) / n)
        assert abs(r1 - f) < 4 * se_r + 1e-3, (f, r1)
        assert abs(x.var() - 1.0) < 4 * se_var, (f, x.var())


def test_ar1_zero_is_the_models_iid_noise():
    """φ = 0 through the chain gives `measure`'s readings bit for bit (same draws)."""
    n = 50
    key = jax.random.key(5)
    y = 1.0 + jnp.linspace(0, 1, n)[:, None] * jnp.array([2000.0, 0.5, 300.0, 14.7])
    active = jnp.zeros((n, 6)).at[20:, 1].set(0.15)
    chain = _chain(mj.Plant(noise_ar=(0.0, 0.0, 0.0, 1e-300)))  # coloured path, φ = 0
    got = _read(chain, y, active, 0.002, key)
    want = jax.vmap(lambda k, yk, ak: mj.measure(yk, ak, 0.002, jax.random.fold_in(key, k)))(
        jnp.arange(n), y, active)
    np.testing.assert_array_equal(got[:, :3], want[:, :3])
    np.testing.assert_allclose(got[:, 3], want[:, 3], rtol=1e-15)


def _ego_reference(u, dt, tau, delay):
    """y(k·dt) of e^{−s·delay}/(τs + 1) driven by u linear between samples (scipy lsim on
    a fine grid that holds every breakpoint, exact for piecewise-linear input)."""
    sub = 20
    t = np.arange((len(u) - 1) * sub + 1) * dt / sub
    ud = np.interp(t - delay, np.arange(len(u)) * dt, u, left=u[0])
    if tau == 0:
        y = ud
    else:
        y = scipy.signal.lsim(([1.0], [tau, 1.0]), ud, t, X0=[u[0] * tau], interp=True)[1]
    return y[::sub]


@pytest.mark.parametrize("tau,delay", [(0.15, 0.1), (0.15, 0.25), (0.0, 0.3), (0.4, 0.0),
                                       (0.15, 1.97)])
def test_ego_lag_and_delay_against_scipy(tau, delay):
    """The slower EGO sensor on a step (seen as a ramp over one sample) and a ramp."""
    n = 60
    u = np.where(np.arange(n) >= 10, 16.0, 14.7) + 0.02 * np.maximum(np.arange(n) - 30, 0)
    y = jnp.stack([jnp.full(n, 3000.0), jnp.full(n, 0.8), jnp.full(n, 300.0),
                   jnp.asarray(u)], axis=1)
    got = _read(_chain(mj.Plant(ego_lag_s=tau, ego_delay_s=delay)), y, jnp.zeros((n, 6)), 0.0,
                None)
    np.testing.assert_allclose(got[:, 3], _ego_reference(u, DT, tau, delay), rtol=1e-10)
    np.testing.assert_array_equal(got[:, :3], y[:, :3])


def test_drift_ramp_and_random_walk():
    """The ramp is exact; the walk starts at 0 with independent increments of variance
    σ²·dt (a long draw, 4σ)."""
    n = 40_000
    rate = np.array([1e-4, -2e-4, 0.0, 0.0])
    rw = np.array([0.0, 0.0, 0.01, 0.03])
    chain = _chain(mj.Plant(drift_rate=rate, drift_rw=rw))
    d = np.asarray(_read(chain, jnp.ones((n, 4)), jnp.zeros((n, 6)), 0.0, jax.random.key(9))) - 1
    t = np.arange(n) * DT
    np.testing.assert_allclose(d[:, :2], rate[:2] * t[:, None], rtol=1e-12, atol=1e-15)
    assert np.all(d[0] == 0)
    for i in (2, 3):
        inc = np.diff(d[:, i])
        var = rw[i] ** 2 * DT
        assert abs(inc.var() / var - 1) < 4 * np.sqrt(2 / n)
        assert abs(np.corrcoef(inc[:-1], inc[1:])[0, 1]) < 4 / np.sqrt(n)


# ------------------------------------------------------------------ selection, nominal


def test_nominal_plant_is_the_model():
    """The nominal plant resolves to no plant at all: the simulators take the code path
    of `plant=None` (bit for bit; the slow test runs it). The adiabatic preset is the
    existing static option."""
    for p in (mj.make_plant("nominal"), mj.Plant(), mj.make_plant(None)):
        assert check_plant(p) == (None, False)
    opts, sens = mj.ModelOptions(delay_mode="none"), mj.SensorOptions(lag_s=(0, 0, 0, 0.1))
    assert apply_plant(None, opts, sens, DT, jnp.float64) == (opts, sens)
    o, s = apply_plant(mj.make_plant("adiabatic"), opts, sens, DT, jnp.float64)
    assert o == mj.ModelOptions(pressure_form="adiabatic", delay_mode="none") and s is sens
    # the dispersion alone changes the engine, not the simulator
    assert check_plant(mj.make_plant("dispersion")) == (None, False)


def test_presets_combine():
    m = mj.make_plant("mismatched")
    c = mj.make_plant("dispersion,fuel_film_map,slow_ego,coloured_noise")
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(m), jax.tree.leaves(c)))
    assert m.dispersion == c.dispersion and len(m.dispersion) == 6
    p = mj.make_plant("slow_ego, drift", ego_delay_s=0.3)
    assert float(p.ego_delay_s) == 0.3 and float(p.ego_lag_s) == 0.15
    assert np.any(np.asarray(p.drift_rw)) and float(p.film_weight) == 0.0
    assert set(mj.PLANT_NAMES) >= {"nominal", "fuel_film_map", "slow_ego", "coloured_noise",
                                   "drift", "adiabatic", "mismatched"}
    stacked = mj.stack_plants([m, mj.make_plant("adiabatic")])
    assert stacked.noise_ar.shape == (2, 4) and stacked.dispersion == ()


@pytest.mark.parametrize("kwargs,match", [
    ({"ego_delay_s": 2.5}, r"Plant\.ego_delay_s must be finite and in \[0\.0, 2\.0\]"),
    ({"ego_lag_s": -0.1}, r"Plant\.ego_lag_s must be finite and in \[0\.0, 10\.0\]"),
    ({"noise_ar": (0, 0, 0, 1.0)}, r"Plant\.noise_ar must be finite and in \(-1\.0, 1\.0\)"),
    ({"film_weight": 1.5}, r"Plant\.film_weight must be finite and in \[0\.0, 1\.0\]"),
    ({"drift_rate": (0, 0, 0.02, 0)}, r"Plant\.drift_rate .* \[-0\.01, 0\.01\]"),
    ({"drift_rw": (0, 0, 0, np.nan)}, r"Plant\.drift_rw must be finite"),
    ({"noise_ar": (0.5, 0.5)}, r"Plant\.noise_ar must have shape \(4,\)"),
    ({"dispersion": (("V_x", 0.1),)}, r"Plant\.dispersion: unknown parameter 'V_x'"),
    ({"dispersion": (("V_i", 0.9),)}, r"Plant\.dispersion\['V_i'\] .* \[0, 0\.5\]"),
])
def test_bad_plant_fields(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mj.Plant(**kwargs)


def test_bad_plant_selection():
    with pytest.raises(ValueError, match=r"unknown preset 'slow_eg'; did you mean 'slow_ego'"):
        mj.make_plant("nominal,slow_eg")
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['lag'\]"):
        mj.make_plant("nominal", lag=0.1)
    with pytest.raises(TypeError, match="plant must be a Plant"):
        check_plant("slow_ego")
    two = mj.stack_plants([mj.make_plant("slow_ego")] * 2)
    with pytest.raises(ValueError, match="leading batch axis"):
        check_plant(two)
    with pytest.raises(ValueError, match="leading size 2, the batch has 3"):
        check_plant(two, 3)
    with pytest.raises(ValueError, match=r"drift_rw > 0 .* needs noise keys"):
        check_plant(mj.make_plant("drift"), keyed=False)


# ------------------------------------------------------------------ in the loop (slow)


def _run(plant=None, n=200, seed=1, **kw):
    sched = mj.make_schedule("prbs", jax.random.key(seed), n)
    ctrl = kw.pop("controller", mj.default_controller(P))
    return mj.simulate_closed_loop(kw.pop("params", P), ctrl, sched, plant=plant, **kw)


@pytest.mark.slow
def test_nominal_plant_bit_for_bit_in_the_loop():
    """plant=None, the nominal preset and `Plant()` give identical trajectories, one
    scenario and batched; a traced all-off plant (vmap) agrees to rounding."""
    kw = dict(noise=0.002, key=jax.random.key(2),
              faults=mj.make_faults({"air_leak": (0.1, 8.0, 14.0)}))
    a = _run(None, **kw)
    for p in (mj.make_plant("nominal"), mj.Plant()):
        b = _run(p, **kw)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)
    sched = mj.make_schedule("prbs", jax.random.key(1), 200)
    thr, off = sched.throttle_deg[None], sched.fuel_offset_kg_s[None]
    ctrl = mj.default_controller(P)
    keys = jnp.stack([jax.random.key(2)])
    b0 = mj.simulate_closed_loop_batch(P, ctrl, thr, fuel_offset_kg_s=off, noise=0.002,
                                       key=keys, faults=kw["faults"])
    b1 = mj.simulate_closed_loop_batch(P, ctrl, thr, fuel_offset_kg_s=off, noise=0.002,
                                       key=keys, faults=kw["faults"], plant=mj.Plant())
    np.testing.assert_array_equal(b0.y_meas, b1.y_meas)
    traced = jax.vmap(lambda pl: _run(pl, **kw).y_meas)(mj.stack_plants([mj.Plant()]))
    np.testing.assert_allclose(traced[0], a.y_meas, rtol=1e-12)


MIXED = ("nominal", "fuel_film_map", "slow_ego", "coloured_noise", "drift", "adiabatic",
         "mismatched")


@pytest.mark.slow
def test_mixed_batch_equals_per_scenario_runs():
    """A batch of mixed plants (batched kernel, and jit∘vmap of the one-scenario loop)
    equals one run per scenario, each with its own concrete plant, to rounding."""
    n = 150
    scheds = [mj.make_schedule("prbs", jax.random.key(10 + i), n) for i in range(len(MIXED))]
    keys = jnp.stack([jax.random.key(20 + i) for i in range(len(MIXED))])
    thr = jnp.stack([s.throttle_deg for s in scheds])
    off = jnp.stack([s.fuel_offset_kg_s for s in scheds])
    plants = [mj.make_plant(x) for x in MIXED]
    stacked = mj.stack_plants(plants)
    fleet = plants[-1].sample_engines(jax.random.key(4), len(MIXED))
    faults = mj.make_faults({"afr_sensor": (0.2, 6.0, np.inf)})
    ctrl = mj.default_controller(P)
    batch = mj.simulate_closed_loop_batch(fleet, ctrl, thr, fuel_offset_kg_s=off, noise=0.002,
                                          key=keys, plant=stacked, faults=faults)
    vm = jax.jit(jax.vmap(lambda p, a, o, k, pl: mj.simulate_closed_loop(
        p, ctrl, a, fuel_offset_kg_s=o, noise=0.002, key=k, plant=pl, faults=faults),
        in_axes=(mj.params_axes(fleet), 0, 0, 0, 0)))(fleet, thr, off, keys, stacked)
    assert np.all(batch.ok) and np.all(vm.ok)
    for i, p in enumerate(plants):
        engine = jax.tree.map(lambda x: x[i], fleet)
        one = mj.simulate_closed_loop(engine, ctrl, scheds[i], noise=0.002, key=keys[i],
                                      plant=p, faults=faults)
        np.testing.assert_allclose(batch.y_meas[i], one.y_meas, rtol=1e-11, err_msg=MIXED[i])
        np.testing.assert_allclose(vm.y_meas[i], one.y_meas, rtol=1e-11, err_msg=MIXED[i])
    # the variants do differ from the nominal plant (on the same engine, schedule, noise)
    diff = np.max(np.abs(np.asarray(batch.y_meas) / np.asarray(batch.y_meas[:1]) - 1), axis=1)
    assert np.all(diff[1:].max(axis=1) > 1e-3)


@pytest.mark.slow
def test_sensors_in_the_loop_against_references():
    """Feed-forward only (the plant does not see its readings): the AFR reading of a slow
    EGO sensor is the scipy lag+delay of the faulty true AFR (the fault gain before the
    sensor's dynamics), and the coloured noise is the chain's AR(1) of the same draws."""
    ctrl = mj.Controller(mj.calibrate_feedforward(P), feedback=False)
    plant = mj.make_plant("slow_ego")
    faults = mj.make_faults({"afr_sensor": (0.2, 7.0, np.inf)})
    tr = _run(plant, n=150, controller=ctrl, faults=faults)
    afr = np.asarray(tr.y_true[:, 3]) * (1 + np.asarray(tr.active[:, 3]))
    np.testing.assert_allclose(tr.y_meas[:, 3], _ego_reference(afr, DT, 0.15, 0.1), rtol=1e-10)
    key = jax.random.key(8)
    col = mj.make_plant("coloured_noise")
    tr = _run(col, n=150, controller=ctrl, noise=0.01, key=key)
    e = (np.asarray(tr.y_meas) / np.asarray(tr.y_true) - 1) / 0.01
    want = np.asarray(_read(_chain(col), jnp.ones((150, 4)), jnp.zeros((150, 6)), 1.0, key)) - 1
    np.testing.assert_allclose(e, want, rtol=1e-8, atol=1e-9)


@pytest.mark.slow
def test_mismatched_engine_log(tmp_path):
    out = tmp_path / "log.csv"
    traj, meta = mj.mismatched_engine_log("injector", magnitude="half", seed=3, duration_s=100.0,
                                          commission_s=60.0, onset_s=75.0, out=out)
    data = mj.read_dataset(out)
    side = json.loads((tmp_path / "log.csv.json").read_text())
    assert side == json.loads(json.dumps(meta))
    assert len(data["time_s"]) == 1000
    onset = np.flatnonzero(data["fault"] != "no_fault")[0]
    assert data["time_s"][onset] == pytest.approx(75.0) and set(data["fault"][onset:]) == {
        "injector"}
    assert side["faults"]["injector"][0] == pytest.approx(-0.075)
    assert side["plant"]["presets"] == ["mismatched"] and len(side["engine"]) == 6
    # the engine is off the model, and the log is not the model's
    assert any(abs(np.asarray(v) / np.asarray(getattr(P, k)) - 1).max() > 0.01
               for k, v in side["engine"].items())
    fleet = mj.make_plant("mismatched").sample_engines(jax.random.key(0), 3)
    assert fleet.V_i.shape == (3,) and not np.allclose(fleet.V_i, P.V_i)
    one = mj.make_plant("mismatched").sample_engine(jax.random.key(0))
    np.testing.assert_array_equal(one.V_i, fleet.V_i[0])
    fresh, _ = mj.mismatched_engine_log("injector", magnitude="half", seed=3, duration_s=100.0,
                                        onset_s=75.0)
    np.testing.assert_array_equal(fresh.y_meas, traj.y_meas)  # reproducible
    with pytest.raises(ValueError, match=r"onset_s must be in \[commission_s, duration_s\)"):
        mj.mismatched_engine_log("injector", onset_s=30.0)
    with pytest.raises(ValueError, match="fault='leak' is not one of"):
        mj.mismatched_engine_log("leak")


@pytest.mark.slow
def test_simulate_command_plant(tmp_path):
    from fdi.commands.cli import main

    out = tmp_path / "d.csv"
    assert main(["simulate", "--plant", "mismatched,drift", "--noise", "0.002", "--samples",
                 "120", "--out", str(out)]) == 0
    side = json.loads((tmp_path / "d.csv.json").read_text())
    assert side["plant"]["presets"] == ["mismatched", "drift"]
    assert side["plant"]["fields"]["ego_delay_s"] == 0.1 and len(side["plant"]["engine"]) == 6
    assert main(["simulate", "--plant", "slow_eg", "--out", str(tmp_path / "e.csv")]) == 2
    assert not (tmp_path / "e.csv").exists()
