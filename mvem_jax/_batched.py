"""A batched closed-loop rollout for sweeps: many scenarios as one structure of arrays.

`simulate_closed_loop` acts on one scenario and a sweep `vmap`s it. This module runs
the same closed loop (the library's `vector_field`, sensors, feed-forward table, PID and
the integrator's fixed-step solver, `ExpRK4` by default or `FusedRK4`, with the same
steps) for a batch laid out for the CPU:

- **Structure of arrays, one array**: the state is a (7, b) array, one row per
  `EngineState` field. The library's vector field acts on it elementwise (it is
  written for scalars and broadcasts); XLA then fuses each right-hand side into ~4
  loops, against ~8 for a pytree of seven (b,) arrays or `vmap`'s default layout.
- **Cache-sized blocks**: the batch is cut into blocks of `block_size` scenarios and
  the whole rollout of one block runs before the next (`lax.map`), so the RK4 stages of
  a block stay in L1. On the 2-core Xeon this was worth ~1.4× in float32 (block 128
  against 1024 scenarios at once; 256 was slower again); float64 is flat in it.
- **No loop machinery per solver step**: a `lax.scan` over controller samples and, per
  sample, the substeps (a `fori_loop` if equal, else written out) call `solver.step` directly
  (`simulate_closed_loop` goes through one `diffeqsolve(StepTo)` per sample, whose
  bookkeeping is paid per step under `vmap`), with the step h = dt/n a compile-time
  constant on a local clock (a traced h, or the per-scenario path's grid t_k + i·h,
  halved the speed).
- **Several devices**: `mesh` (a 1-D `jax.sharding.Mesh`) runs the blocks of each
  device's share under `shard_map`; scenarios never communicate.

The controller is shared by the whole batch; schedules, fuel excitation, faults and
noise keys are per scenario. Parameters are shared (every field of its default shape:
scalars that broadcast over a block, the kernel as it was before fleets) or, field by
field, per scenario (a leading (B,) axis: a fleet of engines, `sample_fleet`). Per-scenario
fields are padded, sharded and blocked like the other per-scenario arrays and enter a
block as (b,) rows ((k, b) for a coefficient vector), which the elementwise vector field
broadcasts against the (7, b) state. Results agree with
`vmap(simulate_closed_loop)` on the fast path to rounding (1e-11 in float64), and meet
the accuracy contract of docs/engine.md section 11 against the adaptive path in float32 and
float64 (`tests/test_batched.py`).
"""

from __future__ import annotations

import math

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec

from ._checks import check_dt, check_throttle, is_traced
from ._closed_loop import STARTS, Controller
from ._faults import N_FAULTS, FaultSet, check_faults, no_faults
from ._fleet import per_scenario_fields
from ._integrate import FIXED_STEP_METHODS, Integrator
from ._jacobian import STIFF_FIELDS, stiff_diagonal, stiff_rows
from ._measurement import measure, true_outputs
from ._params import PARAM_NAMES, EngineParams
from ._pid import pid_init, pid_update
from ._plant import Plant, cast_plant, check_plant, plant_chain, plant_flags, plant_options
from ._plant_sensors import chain_read, chain_start, drift_draws, noise_draws
from ._sensors import SensorOptions, check_sensors, lag_coefficients, lag_init, lag_step, quantise
from ._state import EngineState, Inputs, ModelOptions
from ._steady import steady_state
from ._trajectory import Trajectory, all_finite, fault_label
from ._vector_field import flows, vector_field

RECORDS = ("outputs", "full")
# Per method: (block_size, unroll). RK4-40 keeps its stages in L1 with blocks of 128;
# ExpRK4's fewer, heavier steps ran fastest with 512 and a twice-unrolled step loop
# (2-core Xeon, float32, 512 scenarios per device: 3.4e6 against 2.85e6 at 128).
DEFAULT_KNOBS = {"fast": (512, 2), "rk4": (128, 1)}
DEFAULT_BLOCK_SIZE = DEFAULT_KNOBS["rk4"][0]


def default_knobs(integrator: Integrator) -> tuple[int, int]:
    """(block_size, unroll) used when not given, for this integrator's method."""
    return DEFAULT_KNOBS[integrator.method]
# Newton tolerances for the initial steady state. The library default (1e-10, 1e-12) is
# out of reach in float32 (the root finder runs to max_steps and reports failure although
# the state is right to ~1e-7); these stop at float32 rounding, and `steady_state` still
# applies its own residual test.
_STEADY_TOL = {np.dtype("float32"): (1e-5, 1e-4)}
_STEADY_TOL_DEFAULT = (1e-10, 1e-12)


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
    block_size: int | None = None,
    unroll: int | None = None,
    mesh: jax.sharding.Mesh | None = None,
    sensors: SensorOptions | None = None,
    plant: Plant | None = None,
) -> Trajectory:
    """A batch of closed-loop scenarios in one structure-of-arrays rollout.

    **Arguments:**
    - `params`: an `EngineParams` whose fields are shared (their default shape) or per
      scenario (a leading (B,) axis, e.g. `sample_fleet(key, B, ...)`), in any mix; a
      field of another shape is a `ValueError` naming it and the expected shape.
    - `controller`: shared by the batch (the ECU calibrated once, whatever the engine).
    - `throttle_deg` (B, N) [deg] in [15, 90]; `fuel_offset_kg_s` (B, N) [kg/s] or
      `None` (0).
    - `dt` [s], `t0` [s], `start`, `options`: as in `simulate_closed_loop`.
    - `faults`: a `FaultSet` with fields (B, 6), or (6,) for the whole batch.
    - `integrator`: a fixed-step path (`method="fast"` or `"rk4"`); its steps per
      sample are exactly those of `simulate_closed_loop`.
    - `noise`: relative sensor noise (scalar or (4,)); `key`: a (B,) array of
      `jax.random` keys, one per scenario (as `vmap` over `simulate_closed_loop` takes
      them), or `None` (noise off).
    - `record`: `"outputs"` (default: `time_s`, `throttle_deg`, `fuel_kg_s`, `y_meas`,
      `y_true`, `afr_instant`, `label`, `ok`; `active`, `state` and `controller` are
      `None`, which keeps 8192 × 2070 samples in memory) or `"full"` (every field of
      the per-scenario `Trajectory`).
    - `block_size`: scenarios integrated together (static; a performance knob, the
      result does not depend on it; `None`: 512 for `fast`, 128 for `rk4`). The batch
      is padded to whole blocks.
    - `unroll`: unrolling of the substep loop (static int ≥ 1; `None`: 2 for `fast`,
      1 for `rk4`).
    - `mesh`: a 1-D `jax.sharding.Mesh` to spread the batch over its devices, or
      `None` (one device).
    - `sensors`: the plant's sensor lags and quantisation, `SensorOptions` with fields
      (4,) (shared) or (B, 4) (per scenario), or `None` (ideal sensors), as in
      `simulate_closed_loop`.
    - `plant`: a `Plant` for the whole batch (fields of their default shape), a batch of
      plants (fields with a leading (B,) axis, `stack_plants`: mixed variants), or `None`
      (the model), as in `simulate_closed_loop`. Per-scenario engines (a dispersion) are
      `params`.

    **Returns:** a `Trajectory` whose fields have a leading batch axis (B, N, ...), as
    `vmap(simulate_closed_loop)` gives; `ok` (B,) flags failed or non-finite scenarios.
    """
    dt = check_dt(dt)
    if start not in STARTS:
        raise ValueError(f"start={start!r} is not one of {STARTS}")
    if record not in RECORDS:
        raise ValueError(f"record={record!r} is not one of {RECORDS}")
    if integrator.method not in FIXED_STEP_METHODS:
        raise ValueError("simulate_closed_loop_batch runs the fixed-step paths only "
                         f"(method in {FIXED_STEP_METHODS}); use simulate_closed_loop for "
                         "integrator.method='accurate'")
    if integrator.method in DEFAULT_KNOBS:
        knobs = default_knobs(integrator)
        block_size = knobs[0] if block_size is None else block_size
        unroll = knobs[1] if unroll is None else unroll
    for name, v in (("block_size", block_size), ("unroll", unroll)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    if mesh is not None and len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be 1-D (one axis to shard scenarios over), got axes "
                         f"{mesh.axis_names}")
    if jnp.ndim(throttle_deg) != 2 or 0 in jnp.shape(throttle_deg):
        raise ValueError("throttle_deg must be 2-D (batch, samples) with >= 1 scenario and "
                         f"sample, got shape {jnp.shape(throttle_deg)}")
    if fuel_offset_kg_s is None:
        fuel_offset_kg_s = jnp.zeros(jnp.shape(throttle_deg))
    if jnp.shape(fuel_offset_kg_s) != jnp.shape(throttle_deg):
        raise ValueError(f"fuel_offset_kg_s must have the shape of throttle_deg "
                         f"{jnp.shape(throttle_deg)}, got {jnp.shape(fuel_offset_kg_s)}")
    # A concrete throttle is checked here, before tracing (a ValueError naming the
    # index); throttle and faults are checked again inside the kernel, per device (an
    # `eqx.error_if` on a sharded array outside `shard_map` makes XLA replicate and
    # re-partition it: "involuntary full rematerialization").
    if not is_traced(throttle_deg):
        throttle_deg = check_throttle(throttle_deg)
    dtype = jnp.result_type(params.p_a, throttle_deg)
    batch = jnp.shape(throttle_deg)[0]
    faults = no_faults(dtype) if faults is None else faults
    faults = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, dtype), (batch, N_FAULTS)),
                          faults)
    if key is not None and jnp.shape(key)[:1] != (batch,):
        raise ValueError(f"key must be a ({batch},) array of keys, one per scenario, got "
                         f"shape {jnp.shape(key)}")
    per = per_scenario_fields(params, batch)
    sensors, sensors_per = check_sensors(sensors, batch)
    plant, plant_per = check_plant(plant, batch, keyed=key is not None)
    flags = None
    if plant is not None:
        flags, plant = plant_flags(plant, dt), cast_plant(plant, dtype)
    n_dev = 1 if mesh is None else mesh.devices.size
    per_dev = math.ceil(batch / n_dev)
    block = min(block_size, per_dev)
    padded = n_dev * block * math.ceil(per_dev / block)
    return _rollout(params, controller, jnp.asarray(throttle_deg, dtype),
                    jnp.asarray(fuel_offset_kg_s, dtype), dt, jnp.asarray(t0, dtype), faults,
                    start, options, integrator, jnp.asarray(noise, dtype), key,
                    record, block, padded, unroll, mesh, per, sensors, sensors_per,
                    plant, plant_per, flags)


# --------------------------------------------------------------------- the kernel


def _stack(y: EngineState):
    return jnp.stack(jax.tree.leaves(y))


def _unstack(y) -> EngineState:
    return EngineState(*y)


def _stacked_vector_field(t, y, args):
    """The library's `vector_field` on a (7, b) state array."""
    return _stack(vector_field(t, _unstack(y), args))


def _stacked_diagonal(t, y, args):
    """The MVEM's stiff Jacobian entries (`ExpRK4`, rows `stiff_rows()`) of a (7, b)
    state array, as a (len(STIFF_FIELDS), b) array."""
    d = stiff_diagonal(t, _unstack(y), args)
    return jnp.stack([getattr(d, k) for k in STIFF_FIELDS])


def _pad_rows(x, rows: int):
    """Pad the leading (batch) axis to `rows` by repeating the last scenario."""
    extra = rows - x.shape[0]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)


@eqx.filter_jit
def _rollout(params, controller, throttle, offset, dt, t0, faults, start, options, integrator,
             noise, keys, record, block, padded, unroll, mesh, per, sensors, sensors_per,
             plant, plant_per, flags):
    batch, n = throttle.shape
    pad = lambda x: _pad_rows(x, padded)
    throttle_p, offset_p, faults_p = pad(throttle), pad(offset), jax.tree.map(pad, faults)
    # Per-scenario parameter fields (`per`) travel with the scenarios, the others with
    # the shared arguments; with none, `params_s` is None and the kernel is the shared one.
    params_s = None
    if per:
        spec = jax.tree.unflatten(jax.tree.structure(params),
                                  [name in per for name in PARAM_NAMES])
        params_s, params = eqx.partition(params, spec)
        params_s = jax.tree.map(pad, params_s)
    # A plant (`_plant`) travels like the parameters: shared, or per scenario (`plant_s`).
    plant_s = jax.tree.map(pad, plant) if plant_per else None
    plant = None if plant_per else plant
    init = _initial_state(params, params_s, controller, throttle_p[:, 0], offset_p[:, 0],
                          faults_p, t0, start, options, plant, plant_s, flags)
    sensors_s = jax.tree.map(pad, sensors) if sensors_per else None
    sensors = None if sensors_per else sensors
    scen = (throttle_p, offset_p, faults_p, None if keys is None else pad(keys), *init,
            params_s, sensors_s, plant_s)
    shared = (params, controller, t0, noise, sensors, plant)

    def per_device(shared, scen):
        params, controller, t0, noise, sensors, plant = shared
        # Checks on this device's share of the scenarios (errors raised inside jit).
        scen = (check_throttle(scen[0]), scen[1], check_faults(scen[2]), *scen[3:])
        n_blocks = scen[0].shape[0] // block
        to_blocks = lambda x: x.reshape((n_blocks, block) + x.shape[1:])

        def one_block(s):
            *s, p_s, sens_s, plant_b = s
            # A block's per-scenario fields as rows: (b,) and (b, k) -> (k, b).
            rows = lambda tree: jax.tree.map(lambda x: jnp.moveaxis(x, 0, -1), tree)
            p = params if p_s is None else eqx.combine(rows(p_s), params)
            sens = sensors if sens_s is None else rows(sens_s)
            pl = plant if plant_b is None else rows(plant_b)
            opts, chain = options, None
            if pl is not None:
                opts = plant_options(pl, flags, options)
                chain = plant_chain(pl, flags, sens, dt, column=True)
            return _rollout_block(p, controller, *s, dt, t0, opts, integrator, noise,
                                  record, unroll, sens, chain)

        out = jax.lax.map(one_block, jax.tree.map(to_blocks, scen))
        return jax.tree.map(lambda x: x.reshape((n_blocks * block,) + x.shape[2:]), out)

    if mesh is None:
        out = per_device(shared, scen)
    else:
        spec = PartitionSpec(mesh.axis_names[0])
        out = jax.shard_map(per_device, mesh=mesh, in_specs=(PartitionSpec(), spec),
                            out_specs=spec, check_vma=False)(shared, scen)
    out = jax.tree.map(lambda x: x[:batch], out)
    times = t0 + dt * jnp.arange(n, dtype=throttle.dtype)
    return eqx.tree_at(lambda tr: (tr.time_s, tr.throttle_deg), out,
                       (jnp.broadcast_to(times, throttle.shape), throttle),
                       is_leaf=lambda x: x is None)


def _initial_state(params, params_s, controller, throttle0, offset0, faults, t0, start,
                   options, plant=None, plant_s=None, flags=None):
    """Per scenario: the first fuel command, the initial state (B, 7) and its success.
    `params_s`: the per-scenario parameter fields (leading axis B) or None; `plant`
    (shared) or `plant_s` (per scenario): the plant, or None.

    Computed before `shard_map`: lineax's structure check inside the Newton solve does
    not accept the per-device shapes there."""
    fuel0 = jnp.maximum(controller.table(throttle0) + offset0, 0.0)
    rtol, atol = _STEADY_TOL.get(np.dtype(throttle0.dtype), _STEADY_TOL_DEFAULT)
    if plant is not None:
        options = plant_options(plant, flags, options)
    opts = lambda pl: options if pl is None else plant_options(pl, flags, options)
    ss = jax.vmap(lambda p_s, pl, a, u, f: steady_state(
        params if p_s is None else eqx.combine(p_s, params), a, u, active=f,
        options=opts(pl), rtol=rtol, atol=atol, throw=False))(
        params_s, plant_s, throttle0, fuel0, faults.active(t0))
    y0 = ss.state
    if start == "empty_film":
        y0 = eqx.tree_at(lambda s: s.m_ff, y0, jnp.zeros_like(y0.m_ff))
    return fuel0, _stack(y0).T, ss.success


def _rollout_block(params, controller, throttle, offset, faults, keys, fuel0, y0, ok0, dt,
                   t0, options, integrator, noise, record, unroll, sensors,
                   chain=None) -> Trajectory:
    """The closed loop of one block of b scenarios, state (7, b), time-major inside.
    `sensors`: None, or `SensorOptions` with fields (4,) (shared) or (4, b); `chain`: a
    plant's `SensorChain` in the block's layout (it then holds `sensors`), or None."""
    b, n = throttle.shape
    dtype = throttle.dtype
    times = t0 + dt * jnp.arange(n, dtype=dtype)
    throttle_t, offset_t = throttle.T, offset.T  # one (b,) row per sample for the scan
    term = dfx.ODETerm(_stacked_vector_field)
    solver = integrator.solver(_stacked_diagonal, stiff_rows())
    steps = integrator.step_sizes(dt)

    def measured(y_true, active, k, t):
        off, stuck = faults.sensor_offsets(t)
        if off is not None:
            off, stuck = off.T, stuck.T  # (4, b)
        if keys is None:
            return measure(y_true, active, offset=off, stuck=stuck)
        return jax.vmap(lambda yt, ac, kk, o, s: measure(yt, ac, noise, jax.random.fold_in(
            kk, k), offset=o, stuck=s), in_axes=(1, 1, 0, 1, 1), out_axes=1)(
            y_true, active, keys, off, stuck)

    u0 = Inputs(throttle_t[0], fuel0)
    lag0 = None
    if chain is not None:  # a plant's sensors (`_plant_sensors`)
        lag0 = chain_start(chain, true_outputs(params, _unstack(y0.T), u0,
                                               faults.active(t0).T, options), dtype)
        noise_c = noise[:, None] if noise.ndim == 1 else noise

        def draws(fn, k):
            return jax.vmap(lambda kk: fn(kk, k, dtype), out_axes=1)(keys)
    elif sensors is not None:
        col = lambda x: x[:, None] if x.ndim == 1 else x  # (4,) -> (4, 1) against (4, b)
        coef = tuple(col(c) for c in lag_coefficients(sensors.lag_s, dt, dtype))
        resolution = col(jnp.asarray(sensors.resolution, dtype))
        lag0 = lag_init(true_outputs(params, _unstack(y0.T), u0, faults.active(t0).T,
                                     options))

    def body(carry, xs):
        y, u_prev, pid, ok, lag = carry
        t, k, a, off = xs
        state = _unstack(y)
        active = faults.active(t).T  # (6, b): fault kind first, as the sub-models index it
        y_true = true_outputs(params, state, u_prev, active, options)  # (4, b)
        if chain is not None:
            eps = None if keys is None else draws(noise_draws, k)
            eta = draws(drift_draws, k) if keys is not None and chain.walk else None
            y_meas, lag = chain_read(chain, lag, y_true, active, noise_c, eps, eta, k)
        elif sensors is None:
            y_meas = measured(y_true, active, k, t)
        else:  # lag, fault gain and noise, quantisation (`_sensors`)
            y_lag, lag = lag_step(coef, lag, y_true)
            y_meas = quantise(measured(y_lag, active, k, t), resolution)
        afr_inst = flows(params, state, u_prev, active, options).afr
        base = controller.table(a) + off
        fuel, pid_next, terms = pid_update(controller.gains, pid, y_meas[3], base, dt)
        if not controller.feedback:
            fuel, pid_next = jnp.maximum(base, 0.0), pid
        inputs = Inputs(a, fuel)
        args = (params, inputs, active, options)

        # The integrator's steps (`Integrator.step_sizes`), each a compile-time constant,
        # on a local clock: the MVEM is autonomous once inputs and faults are held
        # (`vector_field` ignores t). The per-scenario path steps on t_k + offsets
        # instead; in float32 that grid's rounding (ulp(200 s) ≈ 1.5e-5 s) jitters its
        # steps, and a traced h here ran at half the speed. Equal steps: a `fori_loop`;
        # graded ones: written out one by one.
        step = lambda h, y: solver.step(term, 0.0, h, y, args, None, False)[0]
        ratio = steps[1] / steps[0] if len(steps) > 1 else 1.0
        if ratio == 1.0:
            y_next = jax.lax.fori_loop(0, len(steps), lambda i, y: step(steps[0], y), y,
                                       unroll=unroll)
        else:  # geometric steps: h carried and multiplied (unrolling them cost 1.5x)
            def graded(i, c):
                y, h = c
                return step(h, y), h * ratio

            y_next = jax.lax.fori_loop(0, len(steps), graded,
                                       (y, jnp.asarray(steps[0], dtype)), unroll=unroll)[0]
        ok = ok & jnp.all(jnp.isfinite(y_next), axis=0)
        rec = dict(fuel=fuel, y_meas=y_meas, y_true=y_true, afr=afr_inst,
                   label=jax.vmap(fault_label)(faults.in_force(t)))
        if record == "full":
            rec.update(active=active, state=state, terms=terms)
        return (y_next, inputs, pid_next, ok, lag), rec

    # PID memory per scenario; `started` is shared (every scenario starts at sample 0).
    pid0 = pid_init(dtype)
    pid0 = pid0._replace(integral=jnp.zeros((b,), dtype), e_prev=jnp.zeros((b,), dtype))
    carry0 = (y0.T, u0, pid0, ok0, lag0)
    (_, _, _, ok, _), rec = jax.lax.scan(body, carry0, (times, jnp.arange(n), throttle_t,
                                                        offset_t))
    # Back to batch-major (b, N, ...), the layout of vmap(simulate_closed_loop).
    bm = lambda x: jnp.moveaxis(x, -1, 0)  # (N, ..., b) -> (b, N, ...)
    vec = lambda x: jnp.moveaxis(x, (0, 1, 2), (1, 2, 0))  # (N, k, b) -> (b, N, k)
    y_meas, y_true, fuel = vec(rec["y_meas"]), vec(rec["y_true"]), bm(rec["fuel"])
    ok = ok & jax.vmap(all_finite)((y_meas, y_true, fuel))
    active = state = terms = None
    if record == "full":
        active = vec(rec["active"])
        state = jax.tree.map(bm, rec["state"])
        terms = jax.tree.map(bm, rec["terms"])
    # time_s and throttle_deg are filled in by the caller (they are the inputs).
    return Trajectory(None, None, fuel, y_meas, y_true, bm(rec["afr"]), active,
                      bm(rec["label"]), state, terms, ok)
