"""Steady states of the MVEM by a Newton root finder (optimistix).

Unknowns (p_i, T_i, n) with the fast states at their equilibria (ṁ_ff = X·ṁ_fi,
delayed values = current ones, λ_s = λ), docs/engine.md section 3.7. Either the fuel is
given, or a target AFR fixes it through ṁ_fi = ṁ_ap/AFR.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from ._checks import check_fuel, check_range, check_throttle, is_traced
from ._faults import INJECTOR, N_FAULTS
from ._params import EngineParams
from ._plant_physics import film_fraction
from ._state import EngineState, Inputs, ModelOptions
from ._submodels import port_flow
from ._vector_field import flows, vector_field

# Rough operating curve (docs/engine.md section 5) for the initial guess only.
_GUESS_DEG = np.array([15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 90.0])
_GUESS_N = np.array([1.2, 2.2, 3.75, 4.28, 4.46, 4.52, 4.55])
_GUESS_P = np.array([0.2, 0.41, 0.73, 0.89, 0.96, 0.985, 1.0])


def _equilibrium_state(params, p_i, T_i, n, inputs, active, options=None) -> EngineState:
    """Fill in the fast states at their equilibrium for given (p_i, T_i, n)."""
    m_fi = (1.0 + active[INJECTOR]) * inputs.fuel_kg_s
    physics = None if options is None else options.physics
    x = film_fraction(params, physics, inputs.throttle_deg, p_i, n)
    y0 = EngineState(p_i, T_i, n, x * m_fi, jnp.ones_like(p_i), m_fi, jnp.ones_like(p_i))
    lam = flows(params, y0, inputs, active, options).lam
    return EngineState(p_i, T_i, n, x * m_fi, lam, m_fi, lam)


class SteadyState(eqx.Module):
    """Result of `steady_state`: the state, the commanded fuel [kg/s] and a success flag."""

    state: EngineState
    fuel_kg_s: jax.Array
    success: jax.Array


def steady_state(
    params: EngineParams,
    throttle_deg,
    fuel_kg_s=None,
    *,
    afr=None,
    active=None,
    options: ModelOptions = ModelOptions(),
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 64,
    throw: bool = True,
) -> SteadyState:
    """Steady state at a throttle angle, given the fuel command or a target AFR.

    **Arguments:**
    - `params`: `EngineParams`.
    - `throttle_deg`: throttle angle [deg], in [15, 90].
    - `fuel_kg_s`: commanded fuel [kg/s] (≥ 0); give this *or* `afr`.
    - `afr`: target air/fuel ratio (> 0); the fuel is then the unknown.
    - `active`: (6,) fault magnitudes in force (default healthy).
    - `options`: `ModelOptions` (the steady state does not depend on the delay mode).
    - `throw`: raise if the solver fails (a `ValueError` naming the inputs when they
      are concrete; `eqx.error_if` inside `jit`). With `throw=False` check `.success`.

    **Returns:** a `SteadyState`; `jit`, `vmap` and `grad` work through it (the root is
    differentiated by the implicit function theorem).
    """
    if (fuel_kg_s is None) == (afr is None):
        raise ValueError("give exactly one of fuel_kg_s or afr")
    throttle_deg = check_throttle(throttle_deg)
    dtype = jnp.result_type(params.p_a, throttle_deg)
    throttle_deg = jnp.asarray(throttle_deg, dtype)
    if fuel_kg_s is not None:
        fuel_kg_s = jnp.asarray(check_fuel(fuel_kg_s), dtype)
    else:
        afr = jnp.asarray(check_range(afr, "afr", 0.0, None, lo_open=True), dtype)
    if active is None:
        active = jnp.zeros(N_FAULTS, dtype)
    if dtype != jnp.float64:
        # float32 cannot meet float64 tolerances: Newton would never report success
        rtol, atol = max(rtol, 1e-5), max(atol, 1e-4)
    out, result = _steady_core(params, throttle_deg, fuel_kg_s, afr, active, options,
                               rtol, atol, max_steps)
    ok = out.success
    if throw:
        if is_traced(ok):
            out = eqx.error_if(out, ~ok, "steady_state: the root finder found no steady "
                               "state for these inputs (throttle, fuel/AFR, faults)")
        elif not bool(ok):
            given = f"fuel_kg_s={float(fuel_kg_s)!r}" if afr is None else f"afr={float(afr)!r}"
            raise ValueError(
                f"steady_state: no steady state found for throttle_deg="
                f"{float(throttle_deg)!r}, {given}, active faults={np.asarray(active).tolist()}"
                f" (solver result: {result}); the engine may stall or the inputs are "
                "outside the model's range"
            )
    return out


@eqx.filter_jit
def _steady_core(params, throttle_deg, fuel_kg_s, afr, active, options, rtol, atol, max_steps):
    dtype = throttle_deg.dtype

    def state_of(z):
        p_i, T_i, n = z[0], z[1] * params.T_a, z[2]
        if afr is None:
            fuel = fuel_kg_s
        else:
            # ṁ_f = ṁ_fi(actual) at steady state; command = actual/(1 + f_inj).
            fuel = port_flow(params, p_i, T_i, n) / afr / (1.0 + active[INJECTOR])
        inputs = Inputs(throttle_deg, fuel)
        return _equilibrium_state(params, p_i, T_i, n, inputs, active,
                                  options), inputs

    def residual(z, _):
        y, inputs = state_of(z)
        d = vector_field(0.0, y, (params, inputs, active, options))
        # dp [bar/s], dT/T_a [1/s], dn [krpm/s] are of similar size near the solution.
        return jnp.stack([d.p_i, d.T_i / params.T_a, d.n])

    z0 = jnp.stack([
        jnp.interp(throttle_deg, _GUESS_DEG, _GUESS_P).astype(dtype),
        jnp.ones((), dtype),
        jnp.interp(throttle_deg, _GUESS_DEG, _GUESS_N).astype(dtype),
    ])
    solver = optx.Newton(rtol=rtol, atol=atol)
    sol = optx.root_find(residual, solver, z0, max_steps=max_steps, throw=False)
    y, inputs = state_of(sol.value)
    res = residual(sol.value, None)
    tol = 1e-6 if dtype == jnp.float64 else 1e-2
    ok = (
        (sol.result == optx.RESULTS.successful)
        & jnp.all(jnp.isfinite(sol.value))
        & (y.n > 0.05) & (y.p_i > 0.0) & (y.p_i < params.p_a) & (y.T_i > 0.0)
        & (jnp.max(jnp.abs(res)) < tol)
    )
    return SteadyState(y, inputs.fuel_kg_s, ok), sol.result
