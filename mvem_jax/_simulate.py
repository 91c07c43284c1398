"""Open-loop simulation of a sampled input trace (inputs held over each sample)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._checks import check_dt, check_fuel, check_noise_key, check_throttle, is_traced
from ._faults import FaultSet, check_faults, no_faults
from ._integrate import Integrator, integrate_sample
from ._measurement import measure, true_outputs
from ._params import EngineParams
from ._plant import Plant, apply_plant, check_plant
from ._plant_sensors import SensorChain, chain_read, chain_start, drift_draws, noise_draws
from ._sensors import SensorOptions, check_sensors, lag_coefficients, lag_init, lag_step, quantise
from ._state import EngineState, Inputs, ModelOptions
from ._steady import steady_state
from ._trajectory import Trajectory, all_finite, fault_label
from ._vector_field import flows, vector_field


def check_trace_lengths(**arrays) -> int:
    """All 1-D and of one length (a clear error naming the odd one out)."""
    lengths = {k: jnp.shape(v) for k, v in arrays.items()}
    shapes = set(lengths.values())
    if len(shapes) != 1 or len(next(iter(shapes))) != 1:
        raise ValueError(f"input traces must be 1-D and of equal length, got shapes {lengths}")
    n = next(iter(shapes))[0]
    if n < 1:
        raise ValueError("input traces must have at least one sample")
    return n


def observe(params, options, noise, key, y, t, k, faults, u_prev, sensors=None,
            lag=None):
    """What the sensors report at t_k: `(active, y_true, y_meas, afr_instant, lag)`.

    The state is the one at t_k; algebraic outputs (the instantaneous AFR) use the
    inputs held just before t_k (`u_prev`), so nothing measured at t_k already sees the
    input that the controller is about to compute from it. With `sensors` (a
    `SensorOptions`), `lag` is `(coefficients, memory)` of the sensor lags (`_sensors`)
    and comes back advanced by one sample; without, it is returned as given. With a
    plant's `SensorChain` as `sensors`, `lag` is the chain's state (`_plant_sensors`)."""
    active = faults.active(t)
    y_true = true_outputs(params, y, u_prev, active, options)
    k_noise = None if key is None else jax.random.fold_in(key, k)
    offset, stuck = faults.sensor_offsets(t)
    if isinstance(sensors, SensorChain):
        dtype = y_true.dtype
        eps = None if key is None else noise_draws(key, k, dtype)
        eta = drift_draws(key, k, dtype) if key is not None and sensors.walk else None
        y_meas, lag = chain_read(sensors, lag, y_true, active, jnp.asarray(noise, dtype), eps,
                                 eta, k)
    elif sensors is None:
        y_meas = measure(y_true, active, noise, k_noise, offset=offset, stuck=stuck)
    else:
        coef, memory = lag
        y_lag, memory = lag_step(coef, memory, y_true)
        y_meas = quantise(measure(y_lag, active, noise, k_noise, offset=offset, stuck=stuck),
                          sensors.resolution)
        lag = (coef, memory)
    afr_inst = flows(params, y, u_prev, active, options).afr
    return active, y_true, y_meas, afr_inst, lag


def sensor_lag_start(sensors, params, options, dt, y0, u0, active0, dtype):
    """`(coefficients, memory)` of the sensor lags at the first sample (at rest at the
    first true output), or None without `sensors`; a plant's `SensorChain`: its state."""
    if sensors is None:
        return None
    if isinstance(sensors, SensorChain):
        return chain_start(sensors, true_outputs(params, y0, u0, active0, options), dtype)
    coef = lag_coefficients(sensors.lag_s, dt, dtype)
    return coef, lag_init(true_outputs(params, y0, u0, active0, options))


def advance(params, options, integrator, dt, active, y, t, inputs):
    """Integrate over [t_k, t_k + dt) with `inputs` and the faults `active` held."""
    return integrate_sample(vector_field, t, dt, y, (params, inputs, active, options),
                            integrator)


def simulate(
    params: EngineParams,
    throttle_deg,
    fuel_kg_s,
    *,
    dt: float = 0.1,
    t0: float = 0.0,
    faults: FaultSet | None = None,
    y0: EngineState | None = None,
    options: ModelOptions = ModelOptions(),
    integrator: Integrator = Integrator(),
    noise=0.0,
    key=None,
    sensors: SensorOptions | None = None,
    plant: Plant | None = None,
) -> Trajectory:
    """Open-loop simulation of one input trace.

    **Arguments:**
    - `params`: `EngineParams`.
    - `throttle_deg` (N,) [deg] in [15, 90]; `fuel_kg_s` (N,) [kg/s] ≥ 0: the inputs,
      held for each sample period.
    - `dt`: sample period [s] (> 0, a Python float: it fixes the step count).
    - `t0`: time of the first sample [s].
    - `faults`: a `FaultSet` (default healthy).
    - `y0`: initial state; default the steady state at the first sample's inputs (and
      the faults in force then).
    - `options`: `ModelOptions`; `integrator`: `Integrator` (fast or accurate path).
    - `noise`, `key`: relative sensor-noise level and its `jax.random` key (off unless
      both are given).
    - `sensors`: `SensorOptions` (first-order lags and quantisation of the measured
      outputs, `y_meas`; `y_true` stays the plant's) or `None` (ideal sensors).
    - `plant`: a `Plant` (`make_plant`), the engine's departures from the model, or
      `None` (the model; as `simulate_closed_loop`).

    **Returns:** a `Trajectory`. Works under `jit` and `vmap` (over traces, parameters,
    faults, plants); `ok` reports solver failures instead of raising.
    """
    dt = check_dt(dt)
    check_trace_lengths(throttle_deg=throttle_deg, fuel_kg_s=fuel_kg_s)
    throttle_deg = check_throttle(throttle_deg)
    fuel_kg_s = check_fuel(fuel_kg_s)
    check_noise_key(noise, key)
    sensors, _ = check_sensors(sensors)
    plant, _ = check_plant(plant, keyed=key is not None)
    dtype = jnp.result_type(params.p_a, throttle_deg)
    options, sensors = apply_plant(plant, options, sensors, dt, dtype)
    faults = no_faults(dtype) if faults is None else faults
    if is_traced(faults):
        faults = check_faults(faults)
    return _simulate(params, jnp.asarray(throttle_deg, dtype), jnp.asarray(fuel_kg_s, dtype),
                     dt, jnp.asarray(t0, dtype), faults, y0, options, integrator,
                     noise, key, sensors)


@eqx.filter_jit
def _simulate(params, throttle, fuel, dt, t0, faults, y0, options, integrator, noise, key,
              sensors):
    ok0 = jnp.array(True)
    if y0 is None:
        ss = steady_state(params, throttle[0], fuel[0], active=faults.active(t0),
                          options=options, throw=False)
        y0, ok0 = ss.state, ss.success
    n = throttle.shape[0]
    times = t0 + dt * jnp.arange(n, dtype=throttle.dtype)

    u_first = Inputs(throttle[0], fuel[0])
    lag0 = sensor_lag_start(sensors, params, options, dt, y0, u_first, faults.active(t0),
                            throttle.dtype)

    def body(carry, xs):
        y, u_prev, ok, lag = carry
        t, k, a, u = xs
        active, y_true, y_meas, afr_inst, lag = observe(params, options, noise, key, y, t, k,
                                                        faults, u_prev, sensors, lag)
        inputs = Inputs(a, u)
        y_next, ok_k = advance(params, options, integrator, dt, active, y, t, inputs)
        rec = (t, a, u, y_meas, y_true, afr_inst, active, fault_label(faults.in_force(t)), y)
        return (y_next, inputs, ok & ok_k, lag), rec

    (_, _, ok, _), rec = jax.lax.scan(body, (y0, u_first, ok0, lag0),
                                      (times, jnp.arange(n), throttle, fuel))
    t, a, u, y_meas, y_true, afr_inst, active, label, states = rec
    traj = Trajectory(t, a, u, y_meas, y_true, afr_inst, active, label, states, None, ok)
    return eqx.tree_at(lambda tr: tr.ok, traj, ok & all_finite((y_meas, y_true)))
