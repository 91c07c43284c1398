"""Each documented bad input of the engine raises a clear, named error."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import mvem_jax as mj

P = mj.EngineParams()
A = np.full(5, 30.0)
U = np.full(5, 0.002)


@pytest.mark.parametrize("bad", [10.0, 95.0, np.nan, np.inf])
def test_throttle_out_of_range(bad):
    a = A.copy()
    a[2] = bad
    with pytest.raises(ValueError, match=r"throttle_deg must be finite and in \[15.0, 90.0\]"):
        mj.simulate(P, a, U)
    with pytest.raises(ValueError, match="throttle_deg"):
        mj.steady_state(P, bad, 0.002)


@pytest.mark.parametrize("bad", [-1e-4, np.nan, np.inf])
def test_fuel_negative_or_not_finite(bad):
    u = U.copy()
    u[1] = bad
    with pytest.raises(ValueError, match=r"fuel_kg_s must be finite and in \[0.0, inf\]"):
        mj.simulate(P, A, u)


def test_throttle_checked_inside_jit():
    f = eqx.filter_jit(lambda a: mj.simulate(P, a, U).y_meas)
    with pytest.raises(eqx.EquinoxRuntimeError, match="throttle_deg"):
        f(jnp.asarray(A).at[0].set(100.0))


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan")])
def test_dt(dt):
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        mj.simulate(P, A, U, dt=dt)


def test_unequal_lengths():
    with pytest.raises(ValueError, match="equal length"):
        mj.simulate(P, A, U[:3])


def test_unknown_fault_and_window():
    with pytest.raises(ValueError, match="unknown fault name 'leak'; allowed names"):
        mj.make_faults({"leak": 0.1})
    with pytest.raises(ValueError, match="end_s=1.0 precedes onset_s=2.0"):
        mj.make_faults({"air_leak": (0.1, 2.0, 1.0)})
    with pytest.raises(ValueError, match="end_s precedes onset_s"):
        mj.FaultSet(jnp.zeros(6), jnp.full(6, 2.0), jnp.full(6, 1.0))
    with pytest.raises(ValueError, match="magnitude must be"):
        mj.make_faults({"injector": -1.5})
    with pytest.raises(ValueError, match="unknown parameter name"):
        mj.replace_params(P, V_x=1.0)


def test_steady_state_not_found_names_inputs():
    with pytest.raises(ValueError, match=r"no steady state found for throttle_deg=40.0, "
                                         r"fuel_kg_s=1e-06"):
        mj.steady_state(P, 40.0, 1e-6)
    ss = mj.steady_state(P, 40.0, 1e-6, throw=False)
    assert not bool(ss.success)
    with pytest.raises(ValueError, match="exactly one of fuel_kg_s or afr"):
        mj.steady_state(P, 40.0)


def test_csv_errors(tmp_path):
    p = tmp_path / "in.csv"
    p.write_text("time_s,fuel_kg_s\n0,1\n0.1,1\n")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['throttle_deg'\]"):
        mj.read_inputs_csv(p)
    p.write_text("time_s,throttle_deg\n0,20\n0.1,20\n0.3,20\n")
    with pytest.raises(ValueError, match="equally spaced"):
        mj.read_inputs_csv(p)
    with pytest.raises(ValueError, match="does not exist"):
        mj.read_inputs_csv(tmp_path / "nope.csv")


def test_options():
    with pytest.raises(ValueError, match="pressure_form='isobaric' is not one of"):
        mj.ModelOptions(pressure_form="isobaric")
    with pytest.raises(ValueError, match="method='rk45' is not one of"):
        mj.Integrator(method="rk45")
