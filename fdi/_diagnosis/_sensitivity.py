"""Fault-signature matrices by autodiff: how much each measured output (and each residual
of a detector) moves per unit of each fault, the quantitative form of the paper's
isolation logic ("a leak shows in AFR, temperature and pressure").

- `signature_matrix_steady`: S[i, j] = (1/y_i) ∂y_i/∂f_j at a steady operating point,
  by `jax.jacfwd` through `mj.steady_state` (Newton root, differentiated by the implicit
  function theorem) and the sensor model. One operating point or a vector of them.
- `signature_matrix_trajectory`: the same along a closed-loop trajectory (PID on the
  measured AFR, so the fuel command, which the detector's independent model takes as
  input, depends on the faults too), by `jax.jacfwd` through the rollout
  (`_closed_loop_fwd`), and the Jacobian of the detector's residuals; each averaged over
  a window after the onset.

Both take `method="fd"` to give central finite differences of the same function instead.
The tests check the autodiff numbers against central differences through the library's
own `mj.steady_state` and `mj.simulate_closed_loop` + `fdi.diagnose`.

Fault order `mj.FAULT_NAMES` (columns), outputs `mj.OUTPUT_NAMES` (rows). A magnitude is
the signed fraction of `mj.FaultSet` (sensor ×(1 + f), leak f·ṁ_at, injector ×(1 + f)),
so "per unit fault" means per 100 % fault; multiply a column by `mj.PAPER_MAGNITUDES`
for the change at the paper's sizes. That is a linearisation at f = 0: the injector and
leak columns are curved (at 40° with the Table-2 fuel, the injector's −15 % moves the
speed by −5.5 % where 0.15 × 0.32 predicts −4.7 %); sensor columns are exact.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import mvem_jax as mj

from .._detection._detector import Detector, diagnose
from ._closed_loop_fwd import fault_activity, initial_carry, rollout

METHODS = ("ad", "fd")
RESIDUALS = ("raw", "filtered")
N_FAULTS = len(mj.FAULT_NAMES)


def _check_method(method, step):
    if method not in METHODS:
        raise ValueError(f"method={method!r} is not one of {METHODS}")
    step = float(step)
    if not (math.isfinite(step) and 0.0 < step < 0.5):
        raise ValueError(f"step must be in (0, 0.5) (a fault fraction), got {step}")
    return step


def _check_magnitudes(magnitudes, dtype):
    if magnitudes is None:
        return jnp.zeros(N_FAULTS, dtype)
    m = jnp.asarray(magnitudes, dtype)
    if m.shape != (N_FAULTS,):
        raise ValueError(f"magnitudes must have shape ({N_FAULTS},) (order FAULT_NAMES), "
                         f"got {m.shape}")
    mc = np.asarray(m)
    lo, hi = mj.MAGNITUDE_RANGE
    if not np.all(np.isfinite(mc)) or np.any((mc < lo) | (mc > hi)):
        raise ValueError(f"magnitudes must be finite and in [{lo}, {hi}], got {mc.tolist()}")
    return m


def _jacobian(f, x, method: str, step: float):
    """(f(x), ∂f/∂x) with the derivative axis last: forward-mode autodiff or central
    differences (each column f(x ± h e_j), all columns in one vmap)."""
    if method == "ad":
        def twice(v):  # one trace of f: the value rides along as aux
            out = f(v)
            return out, out

        jac, val = jax.jacfwd(twice, has_aux=True)(x)
        return val, jac
    eye = jnp.eye(x.shape[0], dtype=x.dtype) * step
    plus = jax.vmap(lambda e: f(x + e))(eye)
    minus = jax.vmap(lambda e: f(x - e))(eye)
    jac = jax.tree.map(lambda p, m: jnp.moveaxis((p - m) / (2.0 * step), 0, -1), plus, minus)
    return f(x), jac


# --------------------------------------------------------------------------- steady


def steady_outputs(params: mj.EngineParams, throttle_deg, magnitudes, *, fuel_kg_s=None,
                   afr=None, options: mj.ModelOptions = mj.ModelOptions()) -> Float[Array, " 4"]:
    """Measured outputs (speed rpm, pressure bar, temperature K, AFR) at the steady state
    with the faults `magnitudes` (6,) permanently in force; the fuel command is given
    (`fuel_kg_s`) or set by a target true AFR (`afr`, an ideal AFR loop)."""
    ss = mj.steady_state(params, throttle_deg, fuel_kg_s, afr=afr, active=magnitudes,
                         options=options)
    inputs = mj.Inputs(jnp.asarray(throttle_deg, ss.fuel_kg_s.dtype), ss.fuel_kg_s)
    y_true = mj.true_outputs(params, ss.state, inputs, magnitudes, options)
    return mj.measure(y_true, magnitudes)


def signature_matrix_steady(
    params: mj.EngineParams,
    throttle_deg,
    fuel_kg_s=None,
    *,
    afr=None,
    table: mj.FeedForwardTable | None = None,
    magnitudes=None,
    relative: bool = True,
    options: mj.ModelOptions = mj.ModelOptions(),
    method: str = "ad",
    step: float = 1e-4,
) -> Float[Array, "*a 4 6"]:
    """∂(measured outputs)/∂(fault magnitudes) at steady operating points.

    **Arguments:**
    - `params`: `mj.EngineParams`.
    - `throttle_deg`: a throttle angle [deg] or a 1-D array of them (one matrix each).
    - `fuel_kg_s`: the fuel command [kg/s] (scalar or one per angle); default: the
      feed-forward `table` at each angle (the ECU's command; the paper's PID is too weak
      to matter at steady state, docs/engine.md section 9).
    - `afr`: instead of a fuel, hold the *true* AFR at this value (an ideal AFR loop):
      the injector and leak columns then show the loop's compensation.
    - `table`: `mj.FeedForwardTable` (default `mj.calibrate_feedforward(params)`).
    - `magnitudes`: (6,) linearisation point (default healthy, 0).
    - `relative`: divide row i by the output y_i at the linearisation point, so an entry
      is the relative change of an output per unit (100 %) fault; else absolute units
      (rpm, bar, K, AFR) per unit fault.
    - `method`: `"ad"` (`jax.jacfwd`) or `"fd"` (central differences with `step`).

    **Returns:** (4, 6) for one angle, (A, 4, 6) for A angles; rows `mj.OUTPUT_NAMES`,
    columns `mj.FAULT_NAMES`.
    """
    step = _check_method(method, step)
    if fuel_kg_s is not None and afr is not None:
        raise ValueError("give at most one of fuel_kg_s or afr")
    thr = np.asarray(throttle_deg, dtype=float)
    if thr.ndim > 1 or thr.size == 0:
        raise ValueError(f"throttle_deg must be a scalar or a non-empty 1-D array, got "
                         f"shape {thr.shape}")
    if np.any(~np.isfinite(thr)) or np.any(thr < 15.0) or np.any(thr > 90.0):
        raise ValueError(f"throttle_deg must be in [15, 90] deg, got {thr.tolist()}")
    dtype = jnp.result_type(params.p_a, thr)
    mag = _check_magnitudes(magnitudes, dtype)
    thr_v = jnp.atleast_1d(jnp.asarray(thr, dtype))
    if afr is None:
        if fuel_kg_s is None:
            table = mj.calibrate_feedforward(params, options=options) if table is None else table
            fuel_kg_s = table(thr_v)
        fuel_v = jnp.broadcast_to(jnp.asarray(fuel_kg_s, dtype), thr_v.shape)
        if np.any(np.asarray(fuel_v) <= 0.0):
            raise ValueError("fuel_kg_s must be > 0")
        S = _steady_core(params, thr_v, fuel_v, None, mag, relative, options, method, step)
    else:
        afr_v = jnp.broadcast_to(jnp.asarray(afr, dtype), thr_v.shape)
        S = _steady_core(params, thr_v, None, afr_v, mag, relative, options, method, step)
    return S[0] if thr.ndim == 0 else S


@eqx.filter_jit
def _steady_core(params, thr, fuel, afr, mag, relative, options, method, step):
    def one(a, f, r):
        y, J = _jacobian(lambda m: steady_outputs(params, a, m, fuel_kg_s=f, afr=r,
                                                  options=options), mag, method, step)
        return J / y[:, None] if relative else J

    if afr is None:
        return jax.vmap(lambda a, f: one(a, f, None))(thr, fuel)
    return jax.vmap(lambda a, r: one(a, None, r))(thr, afr)


# ----------------------------------------------------------------------- trajectory


class TrajectorySignature(eqx.Module):
    """Result of `signature_matrix_trajectory` (N samples, c residual channels).

    **Fields:**
    - `outputs` (4, 6): the window mean of ∂y_meas/∂f (relative to the nominal
      output at each sample if `relative`).
    - `residuals` (c, 6): the window mean of ∂(residual)/∂f, in the detector's units
      (its training ranges if `detector.scaled`); (0, 6) without a detector.
    - `outputs_t` (N, 4, 6), `residuals_t` (N, c, 6): per sample.
    - `y_nominal` (N, 4): measured outputs at the linearisation point;
      `residuals_nominal` (N, c) the residuals and `fuel_nominal` (N,) the fuel command
      there.
    - `window`: (first, last + 1) sample of the average (static).
    """

    outputs: Float[Array, "4 6"]
    residuals: Float[Array, "c 6"]
    outputs_t: Float[Array, "N 4 6"]
    residuals_t: Float[Array, "N c 6"]
    y_nominal: Float[Array, "N 4"]
    residuals_nominal: Float[Array, "N c"]
    fuel_nominal: Float[Array, " N"]
    window: tuple[int, int] = eqx.field(static=True)


def signature_matrix_trajectory(
    params: mj.EngineParams,
    controller: mj.Controller,
    throttle_deg,
    *,
    onset_s,
    end_s=math.inf,
    window_s: float | None = None,
    dt: float = 0.1,
    t0: float = 0.0,
    fuel_offset_kg_s=None,
    detector: Detector | None = None,
    residual: str = "raw",
    magnitudes=None,
    relative: bool = True,
    integrator: mj.Integrator = mj.Integrator(),
    options: mj.ModelOptions = mj.ModelOptions(),
    method: str = "ad",
    step: float = 1e-4,
) -> TrajectorySignature:
    """Jacobians of the closed-loop measured outputs and of a detector's residuals w.r.t.
    the six fault magnitudes along one noise-free closed-loop trajectory.

    **Arguments:**
    - `params`, `controller`: the engine and the ECU (feed-forward + PID).
    - `throttle_deg` (N,) [deg]: the throttle schedule; `fuel_offset_kg_s` (N,) an
      excitation on the fuel (default 0); `dt`, `t0` as in `mj.simulate_closed_loop`.
    - `onset_s`, `end_s` [s]: the fault window (scalars or (6,)); every column's fault
      acts on the samples with onset ≤ t_k < end. The onset must be after t0 (the
      rollout starts from a healthy steady state).
    - `window_s` [s]: length of the average after the onset (default: to the end of the
      fault window or of the data).
    - `detector`: an `fdi.Detector`; its independent model is driven by the throttle
      and the fuel *command* of the closed loop, which the PID makes fault-dependent,
      and starts from the first `max_lag` measured outputs. `residual`: `"raw"` (eq. 15)
      or `"filtered"` (eq. 16).
    - `magnitudes`: (6,) linearisation point (default 0; all six act at once if non-zero).
    - `relative`: output rows relative to the nominal output at each sample.
    - `integrator`: the fast path (`steps_per_second` as in the library).
    - `method`, `step`: `"ad"` (`jax.jacfwd`) or `"fd"` (central differences).

    **Returns:** a `TrajectorySignature`.
    """
    step = _check_method(method, step)
    if residual not in RESIDUALS:
        raise ValueError(f"residual={residual!r} is not one of {RESIDUALS}")
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {dt}")
    thr = np.asarray(throttle_deg, dtype=float)
    if thr.ndim != 1 or thr.size < 2:
        raise ValueError(f"throttle_deg must be 1-D with at least 2 samples, got {thr.shape}")
    n = thr.shape[0]
    if np.any(~np.isfinite(thr)) or np.any(thr < 15.0) or np.any(thr > 90.0):
        raise ValueError("throttle_deg must be in [15, 90] deg")
    dtype = jnp.result_type(params.p_a, thr)
    offset = (jnp.zeros(n, dtype) if fuel_offset_kg_s is None
              else jnp.asarray(fuel_offset_kg_s, dtype))
    if offset.shape != (n,):
        raise ValueError(f"fuel_offset_kg_s must have shape ({n},), got {offset.shape}")
    onset = np.broadcast_to(np.asarray(onset_s, dtype=float), (N_FAULTS,))
    end = np.broadcast_to(np.asarray(end_s, dtype=float), (N_FAULTS,))
    t_end = t0 + n * dt
    if np.any(~np.isfinite(onset)) or np.any(onset <= t0) or np.any(onset >= t_end - dt):
        raise ValueError(f"onset_s must be in ({t0}, {t_end - dt}) s (after the first "
                         f"sample, before the last), got {onset.tolist()}")
    if np.any(end <= onset):
        raise ValueError(f"end_s must be after onset_s, got onset {onset.tolist()}, "
                         f"end {end.tolist()}")
    mag = _check_magnitudes(magnitudes, dtype)
    # window: from the first faulty sample of the earliest fault
    k_on = int(np.ceil((onset.min() - t0) / dt - 1e-9))
    stop = min(end.min(), t_end) if window_s is None else onset.min() + float(window_s)
    if window_s is not None and not (math.isfinite(float(window_s)) and window_s > 0):
        raise ValueError(f"window_s must be > 0, got {window_s}")
    k_stop = min(n, int(np.ceil((stop - t0) / dt - 1e-9)))
    if k_stop <= k_on:
        raise ValueError(f"the averaging window [{onset.min()}, {stop}) s holds no sample")
    if detector is not None and detector.model.n_inputs != 2:
        raise ValueError("the detector's model must take the two inputs (throttle, fuel)")
    y, r, fuel_nom, Jy, Jr = _trajectory_core(params, controller, detector, jnp.asarray(thr, dtype),
                                    offset, mag, jnp.asarray(onset, dtype),
                                    jnp.asarray(end, dtype), jnp.asarray(t0, dtype), dt,
                                    integrator, options, residual, method, step)
    if relative:
        Jy = Jy / y[:, :, None]
    w = slice(k_on, k_stop)
    return TrajectorySignature(jnp.mean(Jy[w], 0), jnp.mean(Jr[w], 0), Jy, Jr, y, r,
                               fuel_nom, (k_on, k_stop))


@eqx.filter_jit
def _trajectory_core(params, controller, detector, throttle, offset, mag, onset, end, t0,
                     dt, integrator, options, residual, method, step):
    n = throttle.shape[0]
    times = t0 + dt * jnp.arange(n, dtype=throttle.dtype)
    carry0 = initial_carry(params, controller, throttle[0], offset[0], options=options)

    def f(m):
        act = fault_activity(times, m, onset, end)
        rec, _ = rollout(params, controller, throttle, offset, act, carry0, t0, dt=dt,
                         integrator=integrator, options=options)
        if detector is None:
            res = jnp.zeros((n, 0), throttle.dtype)
        else:
            u = jnp.stack([throttle, rec.fuel_kg_s], axis=-1)
            d = diagnose(detector, u, rec.y_meas)
            res = d.raw if residual == "raw" else d.filtered
        return rec.y_meas, (res, rec.fuel_kg_s)

    (y, (res, fuel)), (Jy, (Jr, _)) = _jacobian(f, mag, method, step)
    return y, res, fuel, Jy, Jr
