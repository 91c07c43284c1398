"""The MVEM closed loop in plain NumPy/SciPy: the `bench` baselines and the tests' reference.

An independent transcription of `docs/engine.md` sections 3-4 (isothermal
pressure, transport delays as first-order lags, EGO-sensor AFR), the feed-forward
table lookup and the discrete PID of eq. 11 (rectangular integral, backward-difference
derivative, conditional-integration anti-windup), written from the spec in the style
with no JAX; the one NumPy transcription of the engine (tests/test_engine.py solves it
with SciPy as the reference of the accurate path). The throttle's square root is exact,
sqrt(max(1 - z², 0)); the library guards it at 1e-12 to keep its gradient finite at
p_r = 1, which moves β2 by at most 1e-6 and only within 1e-12 of that point. Two ways
to run it, both as users write them:

- `closed_loop_scipy`: one `scipy.integrate.solve_ivp` call per 0.1-s controller
  sample (adaptive RK45 or LSODA), one scenario at a time;
- `closed_loop_rk4`: a fixed-step classical RK4 vectorised over scenarios with NumPy,
  a Python loop over samples and substeps (the same step count as the JAX fast path).

State order: p_i [bar], T_i [K], n [krpm], m_ff [kg/s], lam_s, m_f_d [kg/s], lam_d.
"""

from __future__ import annotations

import math

import numpy as np

# Parameters of docs/engine.md section 4 (the 1.275 L engine).
P_A, T_A, R, KAPPA = 1.013, 293.0, 0.00287, 1.4
M_AT1, ALPHA0, P_C = 5.9403, math.radians(15.0), 0.4125
V_I, V_D, N_CYL = 3 * 564e-6, 1.275, 4.0
S_I, Y_I, H_U = 0.961, -0.07, 43000.0
INERTIA = 0.48 * (2 * math.pi / 60) ** 2 * 1000  # kW·s/krpm²
K_B, L_TH, TAU_F, TAU_EGO = 0.470, 14.67, 0.263, 0.020
X_FILM = (0.1, 0.00889)
ETA_LAM, ETA_N, ETA_N_OFFSET, ETA_P = (-0.0171, 1.741, -0.745), (0.558, 0.392, 0.36), -0.015, \
    (0.827, 0.528, -0.392)
FRICTION, PUMPING = (1.673, 0.272, 0.0135), (0.206, -0.969)
EXHAUST = (500.0 * 120.0 / 720.0, 0.042)
AFR_SETPOINT = 14.7
# Absolute tolerances for solve_ivp: 1e-6 of each state's typical size (rtol-like), so
# the small fuel-film and fuel-flow states are not integrated to a loose 1e-6 kg/s.
ATOL = np.array([1e-6, 3e-4, 4e-6, 1e-10, 1e-6, 2e-9, 1e-6])


def rhs(y, alpha_deg, m_fi, leak_f=0.0, inj_f=0.0):
    """dy/dt for states `y` (7, ...) with the throttle [deg] and the fuel command [kg/s]
    held; vectorised over any trailing shape. `leak_f`: air-leak fraction of ṁ_at lost
    from the manifold; `inj_f`: injector fault, (1 + inj_f)·command is delivered.
    Returns (dy, afr_instant)."""
    p, T, n, mff, lam_s, mfd, lamd = y
    # throttle (3.1)
    b1 = 1.0 - np.cos(np.radians(alpha_deg)) - 0.5 * ALPHA0**2
    pr = np.clip(p / P_A, 0.0, 1.0)
    z = (pr - P_C) / (1.0 - P_C)
    b2 = np.where(pr < P_C, 1.0,
                  np.where(pr >= 1.0, 0.0, np.sqrt(np.maximum(1.0 - z * z, 0.0))))
    m_at = M_AT1 * P_A / math.sqrt(T_A) * b1 * b2
    # ports (3.3), fuel film (3.4)
    m_ap = V_D / (120.0 * R * T) * (S_I * p + Y_I) * n
    x = X_FILM[0] + X_FILM[1] * alpha_deg
    m_fi = (1.0 + inj_f) * m_fi
    m_f = (1.0 - x) * m_fi + mff
    afr = m_ap / np.maximum(m_f, 1e-12)
    lam = afr / L_TH
    # manifold (3.2), isothermal pressure, no EGR; the leak removes leak_f·ṁ_at
    dp = R * T / V_I * (m_at - m_ap - leak_f * m_at)
    dT = R * T / (p * V_I) * (-m_ap * (KAPPA - 1.0) * T + m_at * (KAPPA * T_A - T))
    dmff = (x * m_fi - mff) / TAU_F
    # delays as first-order lags (3.5, 3.6)
    n_rpm = 1000.0 * np.maximum(n, 1e-3)
    tau_d = 60.0 / n_rpm * (1.0 + 1.0 / N_CYL)
    tau_e = EXHAUST[0] / (N_CYL * n_rpm) + EXHAUST[1]
    dmfd = (m_f - mfd) / tau_d
    dlamd = (lam - lamd) / tau_e
    # crankshaft (3.5), spark at MBT (η_θ = 1)
    eta = ((ETA_LAM[0] + ETA_LAM[1] * lam + ETA_LAM[2] * lam**2)
           * (ETA_N[0] * (1.0 - ETA_N[1] * np.maximum(n, 1e-3) ** (-ETA_N[2])) + ETA_N_OFFSET)
           * (ETA_P[0] + ETA_P[1] * p + ETA_P[2] * p**2))
    p_loss = (FRICTION[0] * n + FRICTION[1] * n**2 + FRICTION[2] * n**3
              + p * (PUMPING[0] * n**2 + PUMPING[1] * n) + K_B * n**3)
    dn = (H_U * eta * mfd - p_loss) / (INERTIA * n)
    dlam_s = (lamd - lam_s) / TAU_EGO
    return np.stack([dp, dT, dn, dmff, dlam_s, dmfd, dlamd]), afr


def rhs_scalar(y, alpha_deg, m_fi, leak_f=0.0, inj_f=0.0):
    """`rhs` for one scenario in plain Python floats (`math`), the fast way to write a
    `solve_ivp` right-hand side; equal to `rhs` to rounding (tests/test_bench.py)."""
    p, T, n, mff, lam_s, mfd, lamd = (float(v) for v in y)
    b1 = 1.0 - math.cos(math.radians(alpha_deg)) - 0.5 * ALPHA0**2
    pr = min(max(p / P_A, 0.0), 1.0)
    if pr < P_C:
        b2 = 1.0
    elif pr >= 1.0:
        b2 = 0.0
    else:
        z = (pr - P_C) / (1.0 - P_C)
        b2 = math.sqrt(max(1.0 - z * z, 0.0))
    m_at = M_AT1 * P_A / math.sqrt(T_A) * b1 * b2
    m_ap = V_D / (120.0 * R * T) * (S_I * p + Y_I) * n
    x = X_FILM[0] + X_FILM[1] * alpha_deg
    m_fi = (1.0 + inj_f) * m_fi
    m_f = (1.0 - x) * m_fi + mff
    lam = m_ap / max(m_f, 1e-12) / L_TH
    n_rpm = 1000.0 * max(n, 1e-3)
    tau_d = 60.0 / n_rpm * (1.0 + 1.0 / N_CYL)
    tau_e = EXHAUST[0] / (N_CYL * n_rpm) + EXHAUST[1]
    eta = ((ETA_LAM[0] + ETA_LAM[1] * lam + ETA_LAM[2] * lam**2)
           * (ETA_N[0] * (1.0 - ETA_N[1] * max(n, 1e-3) ** (-ETA_N[2])) + ETA_N_OFFSET)
           * (ETA_P[0] + ETA_P[1] * p + ETA_P[2] * p**2))
    p_loss = (FRICTION[0] * n + FRICTION[1] * n**2 + FRICTION[2] * n**3
              + p * (PUMPING[0] * n**2 + PUMPING[1] * n) + K_B * n**3)
    return np.array([
        R * T / V_I * (m_at - m_ap - leak_f * m_at),
        R * T / (p * V_I) * (-m_ap * (KAPPA - 1.0) * T + m_at * (KAPPA * T_A - T)),
        (H_U * eta * mfd - p_loss) / (INERTIA * n),
        (x * m_fi - mff) / TAU_F,
        (lamd - lam_s) / TAU_EGO,
        (m_f - mfd) / tau_d,
        (lam - lamd) / tau_e,
    ])


def outputs(y):
    """Measured outputs without faults or noise: rpm, bar, K, AFR = L_th·λ_s."""
    return np.stack([1000.0 * y[2], y[0], y[1], L_TH * y[4]], axis=-1 if y.ndim == 1 else 0)


class PID:
    """The discrete PID of eq. 11 on e = AFR_meas − 14.7, added to the feed-forward fuel."""

    def __init__(self, kp=1e-5, ti=100.0, td=0.01, dt=0.1, shape=()):
        self.kp, self.ki, self.kd, self.dt = kp, kp / ti, kp * td, dt
        self.integral = np.zeros(shape)
        self.e_prev = np.zeros(shape)
        self.started = False

    def __call__(self, afr_meas, base):
        e = afr_meas - AFR_SETPOINT
        p = self.kp * e
        d = self.kd * (e - self.e_prev) / self.dt if self.started else 0.0 * e
        integral_new = self.integral + e * self.dt
        saturated = base + p + self.ki * integral_new + d < 0.0
        self.integral = np.where(saturated, self.integral, integral_new)
        self.e_prev, self.started = e, True
        return np.maximum(base + p + self.ki * self.integral + d, 0.0)


def closed_loop_scipy(throttle, offset, y0, table, *, dt=0.1, method="RK45", rtol=1e-6,
                      atol=ATOL, gains=(1e-5, 100.0, 0.01)):
    """One scenario, one `solve_ivp` call per controller sample.

    **Arguments:** `throttle`, `offset` (N,); `y0` (7,); `table` = (angles, fuel).
    **Returns:** `(y_meas (N, 4), fuel (N,), rhs_evaluations)`.
    """
    from scipy.integrate import solve_ivp

    angles, fuel_tab = table
    pid = PID(*gains, dt=dt)
    y = np.asarray(y0, float)
    n = len(throttle)
    y_meas, fuel = np.empty((n, 4)), np.empty(n)
    nfev = 0
    for k in range(n):
        y_meas[k] = outputs(y)
        a = float(throttle[k])
        fuel[k] = u = float(pid(y_meas[k, 3], float(np.interp(a, angles, fuel_tab))
                                + float(offset[k])))
        sol = solve_ivp(lambda t, s: rhs_scalar(s, a, u), (0.0, dt), y, method=method,
                        rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at sample {k}: {sol.message}")
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    return y_meas, fuel, nfev


def closed_loop_rk4(throttle, offset, y0, table, *, n_sub=30, dt=0.1,
                    gains=(1e-5, 100.0, 0.01)):
    """B scenarios at once, classical RK4 with `n_sub` steps per sample.

    **Arguments:** `throttle`, `offset` (B, N); `y0` (7, B); `table` = (angles, fuel).
    **Returns:** `(y_meas (B, N, 4), fuel (B, N))`.
    """
    angles, fuel_tab = table
    b, n = throttle.shape
    pid = PID(*gains, dt=dt, shape=(b,))
    y = np.array(y0, float)
    h = dt / n_sub
    y_meas, fuel = np.empty((b, n, 4)), np.empty((b, n))
    for k in range(n):
        y_meas[:, k] = outputs(y).T
        a = throttle[:, k]
        u = pid(y_meas[:, k, 3], np.interp(a, angles, fuel_tab) + offset[:, k])
        fuel[:, k] = u
        for _ in range(n_sub):
            k1 = rhs(y, a, u)[0]
            k2 = rhs(y + 0.5 * h * k1, a, u)[0]
            k3 = rhs(y + 0.5 * h * k2, a, u)[0]
            k4 = rhs(y + h * k3, a, u)[0]
            y = y + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
    return y_meas, fuel
