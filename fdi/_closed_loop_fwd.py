"""A forward-mode-friendly copy of the closed loop (for fault signatures and estimation).

Why a loop of its own: `mvem_jax.simulate_closed_loop` integrates each sample with
`diffrax.diffeqsolve` and Diffrax's default `RecursiveCheckpointAdjoint`, a
`custom_vjp` that rejects forward-mode autodiff (`jax.jacfwd`, `jax.jvp`), and
`mvem_jax.Integrator` has no field to choose another adjoint. The fault Jacobians here
have six (or one or two) columns and hundreds of rows, which is forward mode's case.
So this module repeats `_closed_loop`'s sampled-data loop line for line (same sensors,
same PID, same fault semantics) and steps the same `FusedRK4` solver on the same
`ODETerm(vector_field)` over the same n equal sub-steps in a `lax.scan`, as
`mvem_jax._fit.rollout` does for the open loop. `tests/test_sensitivity.py` checks it
against `simulate_closed_loop` to rounding (1e-10 relative).

Two differences of interface, both so that the callers can differentiate w.r.t. what
they need:
- the faults come as the per-sample magnitudes in force, `active` (N, 6), not as a
  `FaultSet` (so an onset can be relaxed to a fraction of a sample, `fault_activity`);
- the rollout starts from an explicit `LoopCarry` (engine state, input held before the
  first sample, PID state) and returns the carry at every sample, so a window of a long
  record can be re-simulated from any sample.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

import mvem_jax as mj


class LoopCarry(eqx.Module):
    """What the closed loop carries from sample to sample (before sample k is read).

    **Fields:**
    - `y`: `mj.EngineState` at t_k.
    - `u_prev`: `mj.Inputs` held over [t_{k-1}, t_k) (the algebraic outputs at t_k use it).
    - `pid`: the PID state (`mj.pid_init`'s `PIDState`: integral, last error, started).
    """

    y: mj.EngineState
    u_prev: mj.Inputs
    pid: tuple


class LoopRecord(eqx.Module):
    """Per-sample record of `rollout` (N samples)."""

    y_meas: jax.Array  # (N, 4) measured outputs (sensor faults, noise if asked)
    y_true: jax.Array  # (N, 4)
    fuel_kg_s: jax.Array  # (N,) fuel command computed at t_k
    carry: LoopCarry  # (N,) the carry *before* sample k (so carry[k] restarts at k)


def fault_activity(times, magnitude, onset_s, end_s, *, soft_onset: bool = False):
    """Magnitudes in force at the sample instants, (N, 6).

    Hard (default): f_i where onset_i ≤ t_k < end_i, exactly `FaultSet.active`.
    `soft_onset=True` relaxes the onset to a linear ramp over the sample before it
    (weight clip((t_k − onset)/dt + 1, 0, 1), dt the sample spacing), so the rollout is
    piecewise linear, hence differentiable, in the onset; at an onset on a sample
    instant it equals the hard rule."""
    t = jnp.asarray(times)[:, None]
    if soft_onset:
        dt = t[1, 0] - t[0, 0]
        on = jnp.clip((t - onset_s) / dt + 1.0, 0.0, 1.0)
    else:
        on = (t >= onset_s).astype(t.dtype)
    return jnp.where(t < end_s, on * magnitude, 0.0)


def initial_carry(params, controller, throttle0, offset0=0.0, active0=None,
                  options: mj.ModelOptions = mj.ModelOptions()) -> LoopCarry:
    """The closed loop's default start (`start="steady"`): the steady state at the first
    throttle with the feed-forward fuel, PID at rest."""
    dtype = jnp.result_type(params.p_a, throttle0)
    throttle0 = jnp.asarray(throttle0, dtype)
    fuel0 = jnp.maximum(controller.table(throttle0) + offset0, 0.0)
    active0 = jnp.zeros(6, dtype) if active0 is None else active0
    ss = mj.steady_state(params, throttle0, fuel0, active=active0, options=options,
                         throw=False)
    return LoopCarry(ss.state, mj.Inputs(throttle0, fuel0), mj.pid_init(dtype))


def _advance(params, options, n_sub: int, dt: float, active, y, t, inputs):
    # integrate_sample's fast path without diffeqsolve's loop: the same solver step over
    # the same n equal sub-steps (the model is autonomous, so t only labels the steps).
    h = dt / n_sub
    term, solver = dfx.ODETerm(mj.vector_field), mj.FusedRK4()
    args = (params, inputs, active, options)

    def sub(y, i):
        t0 = t + h * i
        return solver.step(term, t0, t0 + h, y, args, None, False)[0], None

    return jax.lax.scan(sub, y, jnp.arange(n_sub))[0]


def rollout(params, controller, throttle, offset, active, carry0: LoopCarry, t0, *,
            dt: float, k0=0, integrator: mj.Integrator = mj.Integrator(),
            options: mj.ModelOptions = mj.ModelOptions(), noise=0.0, key=None):
    """`simulate_closed_loop`'s loop from `carry0` at t0 (sample index `k0`, used only to
    fold the noise key exactly as the library does).

    **Arguments:** `throttle`, `offset` (N,); `active` (N, 6) the fault magnitudes in
    force at each sample; `dt` a Python float; `integrator` must be the fast path.

    **Returns:** `(LoopRecord, final LoopCarry)`. `jit`, `vmap`, `jacfwd` and `grad` work.
    """
    if integrator.method != "fast":
        raise ValueError("integrator.method must be 'fast' here (the accurate path goes "
                         "through diffeqsolve's reverse-only adjoint)")
    n_sub = integrator.substeps(dt)
    n = throttle.shape[0]
    dtype = throttle.dtype
    times = t0 + dt * jnp.arange(n, dtype=dtype)
    ks = k0 + jnp.arange(n)

    def body(c: LoopCarry, xs):
        t, k, a, off, act = xs
        y_true = mj.true_outputs(params, c.y, c.u_prev, act, options)
        k_noise = None if key is None else jax.random.fold_in(key, k)
        y_meas = mj.measure(y_true, act, noise, k_noise)
        base = controller.table(a) + off
        fuel, pid_next, _ = mj.pid_update(controller.gains, c.pid, y_meas[3], base, dt)
        if not controller.feedback:
            fuel, pid_next = jnp.maximum(base, 0.0), c.pid
        inputs = mj.Inputs(a, fuel)
        y_next = _advance(params, options, n_sub, dt, act, c.y, t, inputs)
        return LoopCarry(y_next, inputs, pid_next), LoopRecord(y_meas, y_true, fuel, c)

    last, rec = jax.lax.scan(body, carry0, (times, ks, throttle, offset, active))
    return rec, last
