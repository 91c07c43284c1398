"""The closed loop as a plain `lax.scan`, for fault signatures and fault-size estimation.

`mvem_jax.simulate_closed_loop` supports forward mode on its fast path (Diffrax's
`DirectAdjoint`), but the two callers here need what it does not offer:
- a restart from *any* sample with the full loop state: engine state, the input held
  before the sample and the PID state (integral, last error). Estimation re-simulates a
  50-sample window of a 2070-sample record from the replayed state at the window's
  start, exactly; `simulate_closed_loop(y0=...)` would restart the PID at rest;
- the faults as the per-sample magnitudes in force, `active` (N, 6), so one compiled
  program serves every fault, window and magnitude (`fault_activity` makes them);
- a cheaper compile: forward mode through one `diffeqsolve` per sample compiles about
  twice as long, and compile time dominates the tests and the quick experiment.

So this module repeats `_closed_loop`'s sampled-data loop line for line (same sensors,
same PID, same fault semantics, same noise folding) and steps the same fixed-step solver
solver on the same `ODETerm(vector_field)` over the same n equal sub-steps in a
`lax.scan`, as `mvem_jax._fit._api.rollout` does for the open loop.
`tests/test_sensitivity.py` checks it against `simulate_closed_loop` (1e-10 relative,
faults and noise on).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import mvem_jax as mj
from mvem_jax._integrate import fixed_steps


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


def fault_activity(times, magnitude, onset_s, end_s):
    """Magnitudes in force at the sample instants, (N, 6): f_i where
    onset_i ≤ t_k < end_i, exactly `FaultSet.active` at every sample."""
    t = jnp.asarray(times)[:, None]
    return jnp.where((t >= onset_s) & (t < end_s), magnitude, 0.0)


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


def _advance(params, options, integrator, dt: float, active, y, t, inputs):
    # integrate_sample's fixed-step path without diffeqsolve's loop (same solver, same
    # steps; the model is autonomous, so t only labels the steps).
    return fixed_steps(mj.vector_field, t, dt, y, (params, inputs, active, options),
                       integrator)


def rollout(params, controller, throttle, offset, active, carry0: LoopCarry, t0, *,
            dt: float, k0=0, integrator: mj.Integrator = mj.Integrator(),
            options: mj.ModelOptions = mj.ModelOptions(), noise=0.0, key=None):
    """`simulate_closed_loop`'s loop from `carry0` at t0 (sample index `k0`, used only to
    fold the noise key exactly as the library does).

    **Arguments:** `throttle`, `offset` (N,); `active` (N, 6) the fault magnitudes in
    force at each sample; `dt` a Python float; `integrator` must be the fast path.

    **Returns:** `(LoopRecord, final LoopCarry)`. `jit`, `vmap`, `jacfwd` and `grad` work.
    """
    if integrator.method == "accurate":
        raise ValueError("integrator.method must be a fixed-step one here (the accurate path goes "
                         "through diffeqsolve's reverse-only adjoint)")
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
        y_next = _advance(params, options, integrator, dt, act, c.y, t, inputs)
        return LoopCarry(y_next, inputs, pid_next), LoopRecord(y_meas, y_true, fuel, c)

    last, rec = jax.lax.scan(body, carry0, (times, ks, throttle, offset, active))
    return rec, last


def simulate_record(params, controller, throttle, offset, active, t0, noise, key, *,
                    dt: float, integrator: mj.Integrator = mj.Integrator(),
                    options: mj.ModelOptions = mj.ModelOptions()) -> LoopRecord:
    """A whole closed-loop record from the default steady start (faults `active` (N, 6),
    noise level `noise` (0 = off) with `key`): `simulate_closed_loop` in this module's
    loop, with the carry before every sample.

    One compiled form serves every record of the same length: the arrays are cast to
    one strong dtype here (a weakly typed `jnp.full(n, 30.0)` would otherwise compile a
    second copy) and a key is always needed (noise 0 with any key is noise-free)."""
    dtype = jnp.result_type(params.p_a, throttle)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return _simulate_record(params, controller, cast(throttle), cast(offset), cast(active),
                            cast(t0), cast(noise), key, float(dt), integrator, options)


@eqx.filter_jit
def _simulate_record(params, controller, throttle, offset, active, t0, noise, key, dt,
                     integrator, options):
    carry0 = initial_carry(params, controller, throttle[0], offset[0], active[0], options)
    rec, _ = rollout(params, controller, throttle, offset, active, carry0, t0, dt=dt,
                     integrator=integrator, options=options, noise=noise, key=key)
    return rec
