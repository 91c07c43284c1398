"""The fit's own rollout: `simulate`'s sampled-data loop for a healthy, noise-free
engine from a given state, per sample the fixed-step path's solver steps
(`_integrate.fixed_steps`) in a `lax.scan` or one `integrate_sample` (see `_fit.py`'s
docstring)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from .._faults import N_FAULTS
from .._integrate import Integrator, fixed_steps, integrate_sample
from .._measurement import true_outputs
from .._params import EngineParams
from .._state import EngineState, Inputs, ModelOptions
from .._steady import steady_state
from .._vector_field import vector_field

STATE_NAMES = tuple(f.name for f in dataclasses.fields(EngineState))

# --------------------------------------------------------------------------- rollout


def _advance(params, y, t, inputs, dt: float, integrator: Integrator, options,
             stepper: str = "steps"):
    args = (params, inputs, jnp.zeros(N_FAULTS, jnp.result_type(t)), options)
    if integrator.method == "accurate" or stepper == "diffeqsolve":
        return integrate_sample(vector_field, t, dt, y, args, integrator)[0]
    # integrate_sample's fixed-step path without diffeqsolve's loop (same numbers to
    # rounding, about 2× quicker to compile and to run, forward or reverse).
    return fixed_steps(vector_field, t, dt, y, args, integrator)


def rollout(params: EngineParams, y0: EngineState, throttle, fuel, u_prev: Inputs, t0,
            dt: float, integrator: Integrator = Integrator(),
            options: ModelOptions = ModelOptions(), stepper: str = "steps"):
    """Healthy, noise-free open-loop rollout: `simulate`'s loop (see the module note).
    `stepper`: `"steps"` (the fast path's solver steps in a scan) or `"diffeqsolve"`
    (`integrate_sample` per sample, as `simulate`).

    **Returns:** `(outputs (n, 4), states (EngineState of (n,)), state after the last
    sample)`; row k is the true output at t_k, computed like `simulate`'s `y_true`
    (`u_prev` is the input held before the first sample)."""
    active = jnp.zeros(N_FAULTS, jnp.result_type(throttle))
    times = t0 + dt * jnp.arange(throttle.shape[0], dtype=throttle.dtype)

    def body(carry, xs):
        y, u_before = carry
        t, a, f = xs
        out = true_outputs(params, y, u_before, active, options)
        inputs = Inputs(a, f)
        y_next = _advance(params, y, t, inputs, dt, integrator, options, stepper)
        return (y_next, inputs), (out, y)

    (y_end, _), (outs, states) = jax.lax.scan(body, (y0, u_prev), (times, throttle, fuel))
    return outs, states, y_end


def _guarded_steady_state(params, throttle, fuel, options) -> EngineState:
    """The steady state, or NaNs where none exists (a solver's trial step may stall the
    engine, e.g. k_b far too large). A `lax.cond` on the success of a gradient-free solve
    keeps the implicit-function derivative, whose linear solve raises on a failed root,
    out of the failing branch, so a bad trial point costs a rejected step, not a crash."""
    ok = steady_state(jax.lax.stop_gradient(params), throttle, fuel, options=options,
                      throw=False).success

    def solve(p):
        return steady_state(p, throttle, fuel, options=options, throw=False).state

    def fail(p):
        nan = jnp.full((), jnp.nan, jnp.result_type(p.p_a, throttle))
        return EngineState(*([nan] * len(STATE_NAMES)))

    return jax.lax.cond(ok, solve, fail, params)


def _stack_state(y: EngineState):
    return jnp.stack([getattr(y, n) for n in STATE_NAMES], axis=-1)


def _unstack_state(x) -> EngineState:
    return EngineState(*[x[..., i] for i in range(len(STATE_NAMES))])
