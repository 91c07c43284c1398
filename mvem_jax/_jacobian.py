"""The diagonal of the MVEM's Jacobian ∂f/∂y, in closed form (for `ExpRK4`).

Every entry but the speed's is written out from the equations of `vector_field`
(the model equations); ∂ṅ/∂n (about −1 /s, the slowest mode) is left at 0, so the speed
is stepped by the classical RK4 part of the solver. `tests/test_solver.py` checks the
entries against `jax.jacfwd` for both pressure forms and delay modes.
"""

from __future__ import annotations

import jax.numpy as jnp

from . import _submodels as sm
from ._faults import LEAK
from ._plant_physics import film_time, pressure_rate
from ._state import EngineState

_TINY = 1e-12  # the guard of `_submodels.throttle_beta2`

KINK_MARGIN = 3e-3
"""From p_r = 1 − `KINK_MARGIN` up, the pressure entry `ExpRK4` uses (`stiff_diagonal`)
is held at its value there instead of following the exact slope (which grows without
bound towards p_r = 1 and is 0 above, where β2 is clipped). Near wide-open throttle the
manifold settles just below ambient, where the slope is about −1900 /s; with the exact
entry, a step that starts at or above ambient (entry: the port flow's −14 /s) would take
its stages into that stiff region explicitly. Below 1 − `KINK_MARGIN` the entry is the
exact slope. The choice and its measurements: docs/engine.md, section 11."""


def throttle_flow_slope(params, throttle_deg, p_i, margin: float = 0.0):
    """∂ṁ_at/∂p_i [kg/(s·bar)]: 0 when choked or at p_r ≥ 1, else
    m_at1·p_a/√T_a·β1·dβ2/dp with dβ2/dp = −z/√(1 − z²)/((1 − p_c)·p_a). With
    `margin` > 0, p_r is first clipped to 1 − `margin` (the slope there holds above it:
    `KINK_MARGIN`)."""
    p_r = jnp.clip(p_i * (1.0 / params.p_a), 0.0, 1.0 - margin)
    scale = 1.0 / (1.0 - params.p_c)
    z = (p_r - params.p_c) * scale
    root = jnp.sqrt(jnp.maximum(1.0 - z**2, _TINY))
    slope = -z / root * (scale / params.p_a)
    slope = jnp.where((p_r < params.p_c) | (p_r >= 1.0), 0.0, slope)
    return (params.m_at1 * params.p_a / jnp.sqrt(params.T_a)
            * sm.throttle_beta1(params, throttle_deg) * slope)


FIELDS = ("p_i", "T_i", "n", "m_ff", "lam_s", "m_f_d", "lam_d")
# The entries `ExpRK4` takes exactly by default: the stiff pressure only (up to −1900 /s
# near wide-open throttle). The fast lags (EGO sensor −50 /s, injection −60 /s, exhaust
# −21 /s) and the temperature (−11 … −25 /s) are left to the RK4 part: their φ's cost
# more than they bought (with the pressure and the three lags the batched kernel ran at
# 0.4× the speed of the pressure alone; the worst error on the stiff cases of
# tests/test_solver.py was 4.5e-4 with every entry, 6.4e-4 with the pressure alone).
STIFF_FIELDS = ("p_i",)


def stiff_diagonal(t, y: EngineState, args, fields=STIFF_FIELDS) -> EngineState:
    """`jacobian_diagonal` with the throttle slope held from p_r = 1 − `KINK_MARGIN`
    up, and the entries outside `fields` the literal 0 (so that `ExpRK4` evaluates no φ
    for them)."""
    full = jacobian_diagonal(t, y, args, margin=KINK_MARGIN)
    return EngineState(*(getattr(full, k) if k in fields else 0.0 for k in FIELDS))


def stiff_rows(fields=STIFF_FIELDS) -> tuple[int, ...]:
    """The rows of `fields` in the batched kernel's (7, b) state."""
    return tuple(FIELDS.index(k) for k in fields)


def jacobian_diagonal(t, y: EngineState, args, margin: float = 0.0) -> EngineState:
    """diag(∂f/∂y) of `vector_field` at (t, y) with `args = (params, inputs, active,
    options)`; the speed entry is 0 (see the module docstring). Units: 1/s. `margin`:
    the throttle slope's (`throttle_flow_slope`; 0, the default, is the exact
    diagonal)."""
    del t
    params, inputs, active, options = args
    R, V, kappa, T_a = params.R, params.V_i, params.kappa, params.T_a
    r_v = R / V
    m_at = sm.throttle_flow(params, inputs.throttle_deg, y.p_i)
    dm_at = throttle_flow_slope(params, inputs.throttle_deg, y.p_i, margin)
    c_ap = params.V_d / (120.0 * R) * y.n  # ṁ_ap = c_ap·(s_i·p_i + y_i)/T_i
    dm_ap = c_ap * params.s_i / y.T_i
    leak = active[LEAK]
    physics = options.physics
    d_p = pressure_rate(options, physics,
                        lambda: r_v * y.T_i * (dm_at * (1.0 - leak) - dm_ap),
                        lambda: kappa * r_v * (dm_at * (T_a - leak * y.T_i) - dm_ap * y.T_i))
    # Ṫ = r_v/p·[−(κ−1)·A·T + ṁ_at(κT_a T − T²) + ṁ_egr(κT_egr T − T²)], A = ṁ_ap·T_i
    a_ap = c_ap * (params.s_i * y.p_i + params.y_i)
    d_T = r_v / y.p_i * (
        -(kappa - 1.0) * a_ap
        + m_at * (kappa * T_a - 2.0 * y.T_i)
        + params.m_egr * (kappa * params.T_egr - 2.0 * y.T_i))
    zero = jnp.zeros_like(y.n)
    if physics is None:
        d_ff = zero - 1.0 / sm.film_time_constant(params)
    else:  # ṁ_ff enters only (X·ṁ_fi − ṁ_ff)/τ_f(p_i, n)
        d_ff = zero - 1.0 / film_time(params, physics, y.p_i, y.n)
    d_s = zero - 1.0 / params.tau_ego
    if options.delay_mode == "lag":
        d_fd = -sm.injection_torque_rate(params, y.n)
        d_ld = -sm.exhaust_rate(params, y.n)
    else:
        d_fd = d_ld = zero
    shape = jnp.broadcast_shapes(*(jnp.shape(x) for x in (y.p_i, y.T_i, y.n)))
    b = lambda x: jnp.broadcast_to(x, shape)
    return EngineState(b(d_p), b(d_T), b(zero), b(d_ff), b(d_s), b(d_fd), b(d_ld))
