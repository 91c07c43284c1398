"""The closed loop: feed-forward table + discrete PID on the measured AFR (paper
section 3, Fig. 5), one scenario per call, a `lax.scan` over controller samples.

At each sample t_k the ECU reads the sensors (faulty, noisy), computes
fuel_k = max(FF(α_k) + excitation_k + PID_k, 0), and holds it with α_k over
[t_k, t_k + dt) while Diffrax integrates the MVEM.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ._checkpoint import CHECKPOINT_AUTO, checkpoint_block, checkpointed_scan, linearised_scan
from ._checks import check_dt, check_noise_key, check_throttle, check_trace, is_traced
from ._faults import FaultSet, check_faults, no_faults
from ._feedforward import FeedForwardTable, calibrate_feedforward
from ._integrate import FIXED_STEP_METHODS, Integrator, fixed_steps
from ._params import EngineParams
from ._pid import PIDGains, paper_gains, pid_init, pid_update
from ._plant import Plant, apply_plant, check_plant
from ._sensors import SensorOptions, check_sensors
from ._simulate import advance, check_trace_lengths, observe, sensor_lag_start
from ._state import EngineState, Inputs, ModelOptions
from ._steady import steady_state
from ._trajectory import Trajectory, all_finite, fault_label
from ._vector_field import vector_field

STARTS = ("steady", "empty_film")


class Controller(eqx.Module):
    """The ECU: a feed-forward table plus the PID on the AFR error.

    **Fields:**
    - `table`: `FeedForwardTable` (throttle → fuel).
    - `gains`: `PIDGains` (default the paper's eq. 11).
    - `feedback`: False runs feed-forward only (PID output 0); static.
    """

    table: FeedForwardTable
    gains: PIDGains = eqx.field(default_factory=paper_gains)
    feedback: bool = eqx.field(default=True, static=True)


def default_controller(params: EngineParams | None = None, gains: PIDGains | None = None,
                       options: ModelOptions = ModelOptions()) -> Controller:
    """The model-calibrated table (AFR 14.7 at 20, 25, …, 60°) with `gains` (default
    the paper's eq. 11, `paper_gains()`, in the float dtype current at the call)."""
    if params is not None and not isinstance(params, EngineParams):
        raise TypeError(f"params must be an EngineParams, got {type(params).__name__}")
    if gains is not None and not isinstance(gains, PIDGains):
        raise TypeError(f"gains must be a PIDGains, got {type(gains).__name__}")
    return Controller(calibrate_feedforward(params, options=options),
                      paper_gains() if gains is None else gains)


def simulate_closed_loop(
    params: EngineParams,
    controller: Controller,
    throttle_deg,
    *,
    fuel_offset_kg_s=None,
    dt: float = 0.1,
    t0: float = 0.0,
    faults: FaultSet | None = None,
    start: str = "steady",
    y0: EngineState | None = None,
    options: ModelOptions = ModelOptions(),
    integrator: Integrator = Integrator(),
    noise=0.0,
    key=None,
    sensors: SensorOptions | None = None,
    checkpoint_every: int | str | None = CHECKPOINT_AUTO,
    plant: Plant | None = None,
) -> Trajectory:
    """One closed-loop scenario.

    **Arguments:**
    - `params`, `controller`: the engine and the ECU.
    - `throttle_deg` (N,) [deg]: the throttle schedule, in [15, 90]; or a `Schedule`
      (`make_schedule`), which brings its own fuel offset.
    - `fuel_offset_kg_s` (N,) [kg/s]: excitation added to the fuel command before the
      clamp (e.g. a PRBS); default 0.
    - `dt` [s]: controller sample period (a Python float).
    - `faults`: `FaultSet`; several faults may be active at once.
    - `start`: `"steady"` (default: the steady state at the first throttle with the
      feed-forward fuel) or `"empty_film"` (the same with ṁ_ff = 0, docs/engine.md section 7:
      the paper's ~38 % first-step AFR overshoot). Ignored if `y0` is given.
    - `options`, `integrator`, `noise`, `key`: as in `simulate`; `noise` > 0 needs a
      `key` (`jax.random.key(seed)`), else a `ValueError`.
    - `sensors`: `SensorOptions`, the plant's sensor lags and quantisation (fields (4,)),
      or `None` (ideal sensors, the default). The ECU's PID and `y_meas` see the
      lagged, quantised readings; `y_true` stays the plant's outputs.
    - `checkpoint_every`: how derivatives go through the loop. An int >= 1 or `"sqrt"`
      (default: ceil(√N)): the loop is a `linearised_scan` (`mvem_jax._checkpoint`):
      each sample's Jacobian with respect to the loop's carry and its derivative along
      the parameters are evaluated vectorised over this many samples at a time, and
      only a small linear recurrence runs sample by sample (reverse mode stores the
      carry and its Jacobians per sample and one block's intermediates, recomputed).
      The accurate (adaptive) integrator, which has no forward mode, is instead
      checkpointed in blocks of this many samples (`mvem_jax.checkpointed_scan`).
      `None`: a plain `lax.scan` differentiated as it stands (every sample's
      intermediates kept; a reverse pass several times slower). Values do not depend
      on it; derivatives only to rounding.
    - `plant`: a `Plant` (`make_plant`), the engine's departures from the model (a
      fuel-film map, the adiabatic manifold, a slower EGO sensor, coloured noise,
      drift), or `None` (the model itself; `make_plant("nominal")` is the same, bit for
      bit). The plant's dispersion is not drawn here: pass its engine as `params`
      (`Plant.sample_engine`).

    **Returns:** a `Trajectory` with `controller` = `PIDTerms` per sample. `jit`-, `vmap`-
    (over schedules, faults, keys, parameters, gains) and `grad`-able; `ok` flags a
    failed or non-finite scenario instead of raising.
    """
    throttle_deg, fuel_offset_kg_s = _check_arguments(params, controller, throttle_deg,
                                                      fuel_offset_kg_s, faults, noise, key)
    sensors, _ = check_sensors(sensors)
    plant, _ = check_plant(plant, keyed=key is not None)
    dt = check_dt(dt)
    if start not in STARTS:
        raise ValueError(f"start={start!r} is not one of {STARTS}")
    if fuel_offset_kg_s is None:
        fuel_offset_kg_s = jnp.zeros(jnp.shape(throttle_deg))
    n = check_trace_lengths(throttle_deg=throttle_deg, fuel_offset_kg_s=fuel_offset_kg_s)
    throttle_deg = check_throttle(throttle_deg)
    dtype = jnp.result_type(params.p_a, throttle_deg)
    options, sensors = apply_plant(plant, options, sensors, dt, dtype)
    faults = no_faults(dtype) if faults is None else faults
    if is_traced(faults):
        faults = check_faults(faults)
    else:
        _check_fault_windows(faults, t0, t0 + n * dt)
    return _closed_loop(params, controller, jnp.asarray(throttle_deg, dtype),
                        jnp.asarray(fuel_offset_kg_s, dtype), dt, jnp.asarray(t0, dtype),
                        faults, start, y0, options, integrator, noise, key, sensors,
                        checkpoint_block(checkpoint_every, n))


def _check_arguments(params, controller, throttle_deg, fuel_offset_kg_s, faults, noise, key):
    """Types first, with messages that name the argument: the usual mistakes (arguments
    swapped, a `Schedule` or a list as the throttle, a dict of faults, an int key)."""
    from collections.abc import Mapping

    from ._schedules import Schedule

    if isinstance(params, Controller) and isinstance(controller, EngineParams):
        raise TypeError("params and controller are swapped: the call is "
                        "simulate_closed_loop(params, controller, throttle_deg, ...)")
    if not isinstance(params, EngineParams):
        raise TypeError(f"params must be an EngineParams, got {type(params).__name__}")
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must be a Controller (e.g. default_controller(params)), "
                        f"got {type(controller).__name__}")
    if isinstance(throttle_deg, Schedule):
        if fuel_offset_kg_s is not None:
            raise ValueError("fuel_offset_kg_s: a Schedule already carries its fuel offset; "
                             "pass the Schedule alone")
        throttle_deg, fuel_offset_kg_s = throttle_deg.throttle_deg, throttle_deg.fuel_offset_kg_s
    throttle_deg = check_trace(throttle_deg, "throttle_deg")
    if fuel_offset_kg_s is not None:
        fuel_offset_kg_s = check_trace(fuel_offset_kg_s, "fuel_offset_kg_s")
    if isinstance(faults, Mapping):
        raise TypeError("faults must be a FaultSet: build one with make_faults("
                        f"{dict(faults)!r})")
    if faults is not None and not isinstance(faults, FaultSet):
        raise TypeError(f"faults must be a FaultSet (make_faults) or None, got "
                        f"{type(faults).__name__}")
    check_noise_key(noise, key)
    return throttle_deg, fuel_offset_kg_s


def _check_fault_windows(faults: FaultSet, t_start, t_end):
    import numpy as np

    from ._faults import FAULT_NAMES

    mag, on, end = (np.asarray(x) for x in (faults.magnitude, faults.onset_s, faults.end_s))
    if mag.ndim != 1:
        return
    for i in np.flatnonzero(mag != 0):
        if on[i] >= t_end or end[i] <= t_start:
            raise ValueError(
                f"fault {FAULT_NAMES[i]!r}: window [{on[i]}, {end[i]}) s lies outside the "
                f"rollout [{t_start}, {t_end}) s")


def _advance(params, options, integrator, dt, active, y, t, inputs):
    """One sample: the fixed-step paths take their solver's steps in a `lax.scan`
    (`fixed_steps`: the same steps as `diffeqsolve`, the same numbers to rounding, and a
    reverse pass without `diffeqsolve`'s bounded-loop bookkeeping); the accurate path
    goes through `advance`."""
    if integrator.method not in FIXED_STEP_METHODS:
        return advance(params, options, integrator, dt, active, y, t, inputs)
    y_next = fixed_steps(vector_field, t, dt, y, (params, inputs, active, options), integrator)
    return y_next, all_finite(y_next)


@eqx.filter_jit
def _closed_loop(params, controller, throttle, offset, dt, t0, faults, start, y0, options,
                 integrator, noise, key, sensors, every):
    n = throttle.shape[0]
    times = t0 + dt * jnp.arange(n, dtype=throttle.dtype)
    fuel0 = jnp.maximum(controller.table(throttle[0]) + offset[0], 0.0)
    ok0 = jnp.array(True)
    if y0 is None:
        ss = steady_state(params, throttle[0], fuel0, active=faults.active(t0),
                          options=options, throw=False)
        y0, ok0 = ss.state, ss.success
        if start == "empty_film":
            y0 = eqx.tree_at(lambda s: s.m_ff, y0, jnp.zeros_like(y0.m_ff))
    u0 = Inputs(throttle[0], fuel0)
    lag0 = sensor_lag_start(sensors, params, options, dt, y0, u0, faults.active(t0),
                            throttle.dtype)

    def body(carry, xs):
        y, u_prev, pid, ok, lag = carry
        t, k, a, off = xs
        active, y_true, y_meas, afr_inst, lag = observe(params, options, noise, key, y, t, k,
                                                        faults, u_prev, sensors, lag)
        base = controller.table(a) + off
        fuel, pid_next, terms = pid_update(controller.gains, pid, y_meas[3], base, dt)
        if not controller.feedback:
            fuel, pid_next = jnp.maximum(base, 0.0), pid
        inputs = Inputs(a, fuel)
        y_next, ok_k = _advance(params, options, integrator, dt, active, y, t, inputs)
        rec = (t, a, fuel, y_meas, y_true, afr_inst, active, fault_label(faults.in_force(t)), y,
               terms)
        return (y_next, inputs, pid_next, ok & ok_k, lag), rec

    carry0 = (y0, u0, pid_init(throttle.dtype), ok0, lag0)
    xs = (times, jnp.arange(n), throttle, offset)
    if every is None:
        (_, _, _, ok, _), rec = jax.lax.scan(body, carry0, xs)
    elif integrator.method in FIXED_STEP_METHODS:
        (_, _, _, ok, _), rec = linearised_scan(body, carry0, xs, every)
    else:  # the adaptive solve has no forward mode (its adjoint is a custom_vjp)
        (_, _, _, ok, _), rec = checkpointed_scan(body, carry0, xs, every)
    t, a, u, y_meas, y_true, afr_inst, active, label, states, terms = rec
    ok = ok & all_finite((y_meas, y_true, u))
    return Trajectory(t, a, u, y_meas, y_true, afr_inst, active, label, states, terms, ok)
