"""The MVEM right-hand side `vector_field(t, y, args)` (docs/engine.md section 3).

`args = (params, inputs, active_faults, options)`: the held inputs and the fault
magnitudes in force during the current sample are data, so the vector field never
looks anything up by time (Diffrax issue 766).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from . import _submodels as sm
from ._faults import INJECTOR, LEAK
from ._params import EngineParams
from ._plant_physics import film_fraction, film_time, pressure_rate
from ._state import EngineState, Inputs, ModelOptions


class Flows(NamedTuple):
    """Algebraic quantities at one instant (all kg/s unless stated)."""

    m_at: jnp.ndarray  # throttle air flow
    m_ap: jnp.ndarray  # port air flow
    leak: jnp.ndarray  # air leak Δl (eq. 18)
    m_fi: jnp.ndarray  # fuel actually injected (after an injector fault)
    m_f: jnp.ndarray  # fuel into the cylinders ṁ_fv + ṁ_ff
    x: jnp.ndarray  # film fraction X [-]
    lam: jnp.ndarray  # instantaneous λ = ṁ_ap/(L_th·ṁ_f) [-]
    afr: jnp.ndarray  # instantaneous AFR = ṁ_ap/ṁ_f [-]


def flows(params: EngineParams, y: EngineState, inputs: Inputs, active,
          options: ModelOptions | None = None) -> Flows:
    """Evaluate the algebraic sub-models at state `y` with held `inputs`; `options`
    matters only with a plant's `physics` (its film fraction)."""
    m_at = sm.throttle_flow(params, inputs.throttle_deg, y.p_i)
    m_ap = sm.port_flow(params, y.p_i, y.T_i, y.n)
    leak = active[LEAK] * m_at  # eq. 18: Δl = f·ṁ_at
    m_fi = (1.0 + active[INJECTOR]) * inputs.fuel_kg_s  # injector fault: (1+f)·command
    if options is None or options.physics is None:
        x = sm.film_fraction(params, inputs.throttle_deg)
    else:
        x = film_fraction(params, options.physics, inputs.throttle_deg, y.p_i, y.n)
    m_f = (1.0 - x) * m_fi + y.m_ff  # eqs. 5–6
    m_f_safe = jnp.maximum(m_f, 1e-12)
    afr = m_ap / m_f_safe
    return Flows(m_at, m_ap, leak, m_fi, m_f, x, afr * (1.0 / params.L_th), afr)


def vector_field(t, y: EngineState, args) -> EngineState:
    """dy/dt of the MVEM. Pure; `jit`/`vmap`/`grad`-able.

    **Arguments:**
    - `t`: time [s] (unused: the model is autonomous once inputs are held).
    - `y`: `EngineState`.
    - `args`: `(params: EngineParams, inputs: Inputs, active: (6,) fault magnitudes in
      force, options: ModelOptions)`.

    **Returns:** an `EngineState` of time derivatives (per second).
    """
    del t
    params, inputs, active, options = args
    f = flows(params, y, inputs, active, options)
    physics = options.physics
    R, V, kappa, T_a = params.R, params.V_i, params.kappa, params.T_a
    # Divisions by parameters as products with scalar reciprocals (see
    # `_submodels.throttle_beta2`): only divisions by states remain vector divisions.
    r_v = R / V

    # Manifold pressure [bar/s] (3.2): the throttle fills, the ports and the leak empty.
    # A plant's `physics` may choose the form per scenario (`pressure_rate`).
    dp = pressure_rate(
        options, physics,
        lambda: r_v * y.T_i * (f.m_at - f.m_ap + params.m_egr - f.leak),
        lambda: kappa * r_v * (  # adiabatic (Hendricks 2000)
            f.m_at * T_a - f.m_ap * y.T_i + params.m_egr * params.T_egr - f.leak * y.T_i))
    # Manifold temperature [K/s] (3.2, seed eq. 2); the leak is not in it (literal eq. 18).
    dT = r_v * y.T_i / y.p_i * (
        -f.m_ap * (kappa - 1.0) * y.T_i
        + f.m_at * (kappa * T_a - y.T_i)
        + params.m_egr * (kappa * params.T_egr - y.T_i)
    )
    # Fuel film [kg/s²] (3.4, seed eq. 4).
    if physics is None:
        dm_ff = (f.x * f.m_fi - y.m_ff) * (1.0 / sm.film_time_constant(params))
    else:  # the plant's film law (`_plant_physics`)
        dm_ff = (f.x * f.m_fi - y.m_ff) * (1.0 / film_time(params, physics, y.p_i, y.n))

    # Transport delays: first-order lags with the delay as time constant, or none.
    if options.delay_mode == "lag":
        m_f_torque, lam_exhaust = y.m_f_d, y.lam_d
        dm_f_d = (f.m_f - y.m_f_d) * sm.injection_torque_rate(params, y.n)
        dlam_d = (f.lam - y.lam_d) * sm.exhaust_rate(params, y.n)
    else:
        m_f_torque, lam_exhaust = f.m_f, f.lam
        dm_f_d = jnp.zeros_like(y.m_f_d)
        dlam_d = jnp.zeros_like(y.lam_d)

    # Crankshaft speed [krpm/s] (3.5, seed eq. 3); η_λ sees the current λ.
    eta_i = sm.indicated_efficiency(params, y.n, y.p_i, f.lam)
    p_loss = (
        sm.friction_power(params, y.n)
        + sm.pumping_power(params, y.n, y.p_i)
        + sm.load_power(params, y.n)
    )
    dn = (params.H_u * eta_i * m_f_torque - p_loss) * (1.0 / params.inertia) / y.n

    # EGO sensor: first-order lag of the exhaust λ (3.6).
    dlam_s = (lam_exhaust - y.lam_s) * (1.0 / params.tau_ego)
    return EngineState(dp, dT, dn, dm_ff, dlam_s, dm_f_d, dlam_d)
