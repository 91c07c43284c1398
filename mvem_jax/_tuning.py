"""A tuned PID of our own (the paper's eq. 11 gains are practically inactive, docs/engine.md
section 9), found from the model's own step response.

Method (documented, reproducible):
1. Open-loop fuel step of `step_fraction` at the throttle angle where the loop gain is
   highest (20°: |∂AFR/∂ṁ_fi| ≈ AFR/ṁ_fi is largest at the smallest fuel flow), from the
   steady state with the feed-forward fuel, the AFR read through the EGO sensor, sampled
   finely (1 ms).
2. Fit a first-order-plus-dead-time model K·e^(−θs)/(τs + 1) by the two-point method
   (Smith): t28, t63 at 28.3 % and 63.2 % of the final change, τ = 1.5·(t63 − t28),
   θ = t63 − τ; the ECU's zero-order hold adds dt/2 to the dead time.
3. SIMC rules (Skogestad 2003) with closed-loop time constant τ_c (default the dead
   time, the "tight" choice, floored at one sample): K_p = τ/(|K|·(τ_c + θ)),
   T_i = min(τ, 4·(τ_c + θ)), T_d = 0 (a PI: the derivative only amplifies EGO noise).
Tuning at the highest-gain point keeps the loop stable over the whole 20–60° range
(elsewhere it is slower, never more aggressive).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._feedforward import FeedForwardTable, calibrate_feedforward
from ._integrate import Integrator
from ._params import EngineParams
from ._pid import PIDGains
from ._simulate import simulate
from ._state import ModelOptions
from ._steady import steady_state


def fopdt_step_fit(t, y, y0, y_final):
    """Two-point (28.3 % / 63.2 %) FOPDT fit of a step response sampled at times `t`.

    **Returns:** `(tau, theta)` in the units of `t` (step applied at t = 0)."""
    frac = (np.asarray(y) - y0) / (y_final - y0)
    t28 = float(np.interp(0.283, np.maximum.accumulate(frac), t))
    t63 = float(np.interp(0.632, np.maximum.accumulate(frac), t))
    tau = 1.5 * (t63 - t28)
    return tau, max(t63 - tau, 0.0)


def tune_pid(
    params: EngineParams | None = None,
    table: FeedForwardTable | None = None,
    *,
    throttle_deg: float = 20.0,
    dt: float = 0.1,
    step_fraction: float = 0.05,
    tau_c: float | None = None,
    options: ModelOptions = ModelOptions(),
    setpoint: float = 14.7,
) -> tuple[PIDGains, dict]:
    """SIMC PI gains from the model's fuel→AFR step response (see the module docstring).

    **Returns:** `(gains, info)`, `info` holding K [AFR per kg/s], τ, θ, τ_c [s]."""
    params = EngineParams() if params is None else params
    table = calibrate_feedforward(params, options=options) if table is None else table
    fuel0 = float(table(jnp.asarray(throttle_deg)))
    fuel1 = fuel0 * (1.0 + step_fraction)
    h, t_end = 1e-3, 3.0
    n = int(round(t_end / h))
    a = np.full(n, throttle_deg)
    u = np.full(n, fuel1)
    y0 = steady_state(params, throttle_deg, fuel0, options=options).state
    tr = simulate(params, a, u, dt=h, y0=y0, options=options,
                  integrator=Integrator(steps_per_second=int(1 / h)))
    afr = np.asarray(tr.y_true[:, 3])
    afr_final = float(params.L_th) * float(
        steady_state(params, throttle_deg, fuel1, options=options).state.lam_s)
    gain = (afr_final - afr[0]) / (fuel1 - fuel0)
    tau, theta = fopdt_step_fit(np.asarray(tr.time_s), afr, afr[0], afr_final)
    theta = theta + 0.5 * dt  # the ECU's sample-and-hold
    tau = max(tau, 1e-3)
    tau_c = max(theta, dt) if tau_c is None else float(tau_c)
    kp = tau / (abs(gain) * (tau_c + theta))
    ti = min(tau, 4.0 * (tau_c + theta))
    info = {"K_afr_per_kg_s": gain, "tau_s": tau, "theta_s": theta, "tau_c_s": tau_c,
            "throttle_deg": throttle_deg, "method": "FOPDT two-point fit + SIMC PI"}
    return PIDGains(kp=kp, ti=ti, td=0.0, setpoint=setpoint), info


CONTROLLERS: tuple[str, ...] = ("paper", "tuned")
"""The named PID gain sets: the paper's eq. 11 and the SIMC-tuned PI of `tune_pid`."""


def controller_gains(name: str = "paper", params: EngineParams | None = None,
                     table: FeedForwardTable | None = None, *,
                     options: ModelOptions = ModelOptions()) -> PIDGains:
    """The PID gains of a named controller, built the same way everywhere.

    **Arguments:**
    - `name`: `"paper"` (eq. 11, `paper_gains()`: a loop so slow it is practically
      feed-forward only) or `"tuned"` (the SIMC PI of `tune_pid` with its defaults: the
      tight choice τ_c = dead time at the highest-gain point, 20°, a real lambda loop
      that compensates faults in the fuel command).
    - `params`, `table`, `options`: the engine and the feed-forward table the tuned gains
      are found on (defaults: `EngineParams()` and its calibrated table); not used by
      `"paper"`.

    **Returns:** a `PIDGains`.
    """
    from ._checks import did_you_mean
    from ._pid import paper_gains

    if name == "paper":
        return paper_gains()
    if name == "tuned":
        return tune_pid(params, table, options=options)[0]
    raise ValueError(f"controller name must be one of {', '.join(CONTROLLERS)}, got "
                     f"{name!r}{did_you_mean(name, CONTROLLERS)}")
