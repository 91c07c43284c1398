"""A batched closed-loop rollout for sweeps: many scenarios as one structure of arrays.

`simulate_closed_loop` acts on one scenario and a sweep `vmap`s it; inside, every
0.1-s sample is its own `diffeqsolve` with `StepTo`, and under `vmap` Diffrax's loop
bookkeeping (step-size controller, saving, result codes, the `while_loop` that runs in
lockstep) is paid per RK4 step on top of the four right-hand-side evaluations. Here the
batch is laid out as one `EngineState` of (B,) arrays; the library's own vector field,
sensors and PID act on it elementwise; a `lax.scan` runs over controller samples and a
`fori_loop` over the RK4 substeps of each sample calls `FusedRK4.step` directly (the same
fused update as the fast path, without the loop machinery around it). Same physics, same
step count and the same time grid as `simulate_closed_loop(..., integrator=Integrator())`,
so both agree to rounding; the accuracy contract (mvem.md section 11) is checked against
the adaptive path in `tests/test_batched.py`.

Parameters and the controller are shared by the whole batch (scalars); schedules,
fuel excitation, faults and noise keys are per scenario. For a batch of different
engines, `vmap` the per-scenario `simulate_closed_loop` instead.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_dt, check_throttle, is_traced
from ._closed_loop import STARTS, Controller
from ._faults import N_FAULTS, FaultSet, check_faults, no_faults
from ._integrate import FusedRK4, Integrator
from ._measurement import measure, true_outputs
from ._params import EngineParams
from ._pid import pid_init, pid_update
from ._state import EngineState, Inputs, ModelOptions
from ._steady import steady_state
from ._trajectory import Trajectory, all_finite, fault_label
from ._vector_field import flows, vector_field

RECORDS = ("outputs", "full")
# Newton tolerances for the initial steady state. The library default (1e-10, 1e-12) is
# out of reach in float32 (the root finder runs to max_steps and reports failure although
# the state is right to ~1e-7); these reach float32 rounding and are still checked by
# `steady_state`'s own residual test.
_STEADY_TOL = {np.dtype("float32"): (1e-5, 1e-4), np.dtype("float64"): (1e-10, 1e-12)}


def simulate_closed_loop_batch(
    params: EngineParams,
    controller: Controller,
    throttle_deg,
    *,
    fuel_offset_kg_s=None,
    dt: float = 0.1,
    t0: float = 0.0,
    faults: FaultSet | None = None,
    start: str = "steady",
    options: ModelOptions = ModelOptions(),
    integrator: Integrator = Integrator(),
    noise=0.0,
    key=None,
    record: str = "outputs",
    unroll: int = 1,
) -> Trajectory:
    """A batch of closed-loop scenarios in one structure-of-arrays rollout.

    **Arguments:**
    - `params`, `controller`: shared by the batch (scalar fields).
    - `throttle_deg` (B, N) [deg] in [15, 90]; `fuel_offset_kg_s` (B, N) [kg/s] or
      `None` (0).
    - `dt` [s], `t0` [s], `start`, `options`: as in `simulate_closed_loop`.
    - `faults`: a `FaultSet` with fields (B, 6), or (6,) for the whole batch.
    - `integrator`: must be the fast path (`method="fast"`); its `steps_per_second`
      sets the RK4 substeps per sample exactly as in `simulate_closed_loop`.
    - `noise`: relative sensor noise (scalar or (4,)); `key`: a (B,) array of
      `jax.random` keys (one per scenario, as `vmap` over `simulate_closed_loop` would
      take) or `None` (noise off).
    - `record`: `"outputs"` (default: `time_s`, `throttle_deg`, `fuel_kg_s`, `y_meas`,
      `y_true`, `afr_instant`, `label`, `ok`; `active`, `state` and `controller` are
      `None`, which keeps memory at 8192 × 2070 samples reasonable) or `"full"` (every
      field of the per-scenario `Trajectory`).
    - `unroll`: unrolling of the substep loop (an int ≥ 1, or `True` for all of it).

    **Returns:** a `Trajectory` whose fields have a leading batch axis (B, N, ...), as
    `vmap(simulate_closed_loop)` would give; `ok` (B,) flags failed scenarios.
    """
    dt = check_dt(dt)
    if start not in STARTS:
        raise ValueError(f"start={start!r} is not one of {STARTS}")
    if record not in RECORDS:
        raise ValueError(f"record={record!r} is not one of {RECORDS}")
    if integrator.method != "fast":
        raise ValueError("simulate_closed_loop_batch runs the fixed-step fast path only; "
                         "use simulate_closed_loop for integrator.method='accurate'")
    if not (unroll is True or (isinstance(unroll, int) and unroll >= 1)):
        raise ValueError(f"unroll must be an int >= 1 or True, got {unroll!r}")
    if jnp.ndim(throttle_deg) != 2 or jnp.shape(throttle_deg)[1] < 1:
        raise ValueError("throttle_deg must be 2-D (batch, samples) with >= 1 sample, got "
                         f"shape {jnp.shape(throttle_deg)}")
    if fuel_offset_kg_s is None:
        fuel_offset_kg_s = jnp.zeros(jnp.shape(throttle_deg))
    if jnp.shape(fuel_offset_kg_s) != jnp.shape(throttle_deg):
        raise ValueError(f"fuel_offset_kg_s must have the shape of throttle_deg "
                         f"{jnp.shape(throttle_deg)}, got {jnp.shape(fuel_offset_kg_s)}")
    throttle_deg = check_throttle(throttle_deg)
    dtype = jnp.result_type(params.p_a, throttle_deg)
    batch = jnp.shape(throttle_deg)[0]
    faults = no_faults(dtype) if faults is None else faults
    if is_traced(faults):
        faults = check_faults(faults)
    faults = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (batch, N_FAULTS)),
                          faults)
    if key is not None and jnp.shape(key)[:1] != (batch,):
        raise ValueError(f"key must be a ({batch},) array of keys, one per scenario, got "
                         f"shape {jnp.shape(key)}")
    return _rollout(params, controller, jnp.asarray(throttle_deg, dtype),
                    jnp.asarray(fuel_offset_kg_s, dtype), dt, jnp.asarray(t0, dtype), faults,
                    start, options, integrator.substeps(dt), noise, key, record, unroll)


def _initial_state(params, controller, throttle0, fuel0, active0, start, options):
    rtol, atol = _STEADY_TOL.get(np.dtype(throttle0.dtype), _STEADY_TOL[np.dtype("float64")])
    ss = jax.vmap(lambda a, u, f: steady_state(params, a, u, active=f, options=options,
                                               rtol=rtol, atol=atol, throw=False))(
        throttle0, fuel0, active0)
    y0 = ss.state
    if start == "empty_film":
        y0 = eqx.tree_at(lambda s: s.m_ff, y0, jnp.zeros_like(y0.m_ff))
    return y0, ss.success


@eqx.filter_jit
def _rollout(params, controller, throttle, offset, dt, t0, faults, start, options, n_sub,
             noise, keys, record, unroll):
    n = throttle.shape[1]
    dtype = throttle.dtype
    times = t0 + dt * jnp.arange(n, dtype=dtype)
    # Time-major inputs: one (B,) row per sample for the scan.
    throttle_t, offset_t = throttle.T, offset.T
    fuel0 = jnp.maximum(controller.table(throttle_t[0]) + offset_t[0], 0.0)
    y0, ok0 = _initial_state(params, controller, throttle_t[0], fuel0, faults.active(t0),
                             start, options)
    term = dfx.ODETerm(vector_field)
    solver = FusedRK4()
    sub = jnp.arange(n_sub + 1, dtype=jnp.result_type(t0, float))
    n_scen = throttle.shape[0]

    def measured(y_true, active, k):
        if keys is None:
            return measure(y_true, active)
        return jax.vmap(lambda yt, ac, kk: measure(yt, ac, noise, jax.random.fold_in(kk, k)),
                        in_axes=(1, 1, 0), out_axes=1)(y_true, active, keys)

    def body(carry, xs):
        y, u_prev, pid, ok = carry
        t, k, a, off = xs
        active = faults.active(t).T  # (6, B): fault kind first, as the sub-models index it
        y_true = true_outputs(params, y, u_prev, active, options)  # (4, B)
        y_meas = measured(y_true, active, k)
        afr_inst = flows(params, y, u_prev, active).afr
        base = controller.table(a) + off
        fuel, pid_next, terms = pid_update(controller.gains, pid, y_meas[3], base, dt)
        if not controller.feedback:
            fuel, pid_next = jnp.maximum(base, 0.0), pid
        inputs = Inputs(a, fuel)
        args = (params, inputs, active, options)
        # The fast path's grid: n_sub equal steps, the last one ending exactly at t + dt.
        ts = (t + (dt / n_sub) * sub).at[-1].set(t + dt)

        def substep(i, y):
            return solver.step(term, ts[i], ts[i + 1], y, args, None, False)[0]

        y_next = jax.lax.fori_loop(0, n_sub, substep, y, unroll=unroll)
        ok_next = ok & all_finite_batch(y_next)
        label = jax.vmap(fault_label, in_axes=1)(active)
        rec = dict(fuel=fuel, y_meas=y_meas, y_true=y_true, afr=afr_inst, label=label)
        if record == "full":
            rec.update(active=active, state=y, terms=terms)
        return (y_next, inputs, pid_next, ok_next), rec

    # PID memory per scenario; `started` is shared (every scenario starts at sample 0).
    pid0 = pid_init(dtype)
    pid0 = pid0._replace(integral=jnp.broadcast_to(pid0.integral, (n_scen,)),
                         e_prev=jnp.broadcast_to(pid0.e_prev, (n_scen,)))
    carry0 = (y0, Inputs(throttle_t[0], fuel0), pid0, ok0)
    (_, _, _, ok), rec = jax.lax.scan(body, carry0, (times, jnp.arange(n), throttle_t,
                                                     offset_t))
    # Back to batch-major (B, N, ...), the layout of vmap(simulate_closed_loop).
    bm = lambda x: jnp.moveaxis(x, -1, 0)  # (N, ..., B) -> (B, N, ...)
    y_meas = jnp.moveaxis(rec["y_meas"], (0, 1, 2), (1, 2, 0))
    y_true = jnp.moveaxis(rec["y_true"], (0, 1, 2), (1, 2, 0))
    fuel = bm(rec["fuel"])
    ok = ok & jax.vmap(all_finite)((y_meas, y_true, fuel))
    time_s = jnp.broadcast_to(times, throttle.shape)
    active = state = terms = None
    if record == "full":
        active = jnp.moveaxis(rec["active"], (0, 1, 2), (1, 2, 0))
        state = jax.tree.map(bm, rec["state"])
        terms = jax.tree.map(bm, rec["terms"])
    return Trajectory(time_s, throttle, fuel, y_meas, y_true, bm(rec["afr"]), active,
                      bm(rec["label"]), state, terms, ok)


def all_finite_batch(y: EngineState):
    """(B,) bool: every state component of each scenario is finite."""
    leaves = jax.tree.leaves(y)
    out = jnp.isfinite(leaves[0])
    for leaf in leaves[1:]:
        out = out & jnp.isfinite(leaf)
    return out
