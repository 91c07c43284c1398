"""An independent NumPy transcription of mvem.md section 3 (written from the spec, not
from the library) for reference solves with SciPy. State order:
p_i, T_i, n, m_ff, lam_s, m_f_d, lam_d (delay mode 'lag', isothermal pressure)."""

import math

import numpy as np

P_A, T_A, R, KAPPA = 1.013, 293.0, 0.00287, 1.4
M_AT1, ALPHA0, P_C = 5.9403, math.radians(15.0), 0.4125
V_I, V_D, N_CYL = 1.692e-3, 1.275, 4
S_I, Y_I, H_U = 0.961, -0.07, 43000.0
INERTIA = 0.48 * (2 * math.pi / 60) ** 2 * 1000
K_B, L_TH, TAU_F, TAU_EGO = 0.470, 14.67, 0.263, 0.020


def rhs(y, alpha_deg, m_fi_cmd, leak_f=0.0, inj_f=0.0):
    p, T, n, mff, lam_s, mfd, lamd = y
    b1 = 1 - math.cos(math.radians(alpha_deg)) - ALPHA0**2 / 2
    pr = min(max(p / P_A, 0.0), 1.0)
    b2 = 1.0 if pr < P_C else math.sqrt(max(1 - ((pr - P_C) / (1 - P_C)) ** 2, 0.0))
    m_at = M_AT1 * P_A / math.sqrt(T_A) * b1 * b2
    m_ap = V_D / (120 * R * T) * (S_I * p + Y_I) * n
    m_fi = (1 + inj_f) * m_fi_cmd
    X = 0.1 + 0.00889 * alpha_deg
    m_f = (1 - X) * m_fi + mff
    lam = m_ap / m_f / L_TH
    dp = R * T / V_I * (m_at - m_ap - leak_f * m_at)
    dT = R * T / (p * V_I) * (-m_ap * (KAPPA - 1) * T + m_at * (KAPPA * T_A - T))
    dmff = (X * m_fi - mff) / TAU_F
    n_rpm = 1000 * n
    tau_d = 60 / n_rpm * (1 + 1 / N_CYL)
    tau_e = 500 * 120 / (720 * N_CYL * n_rpm) + 0.042
    eta = ((-0.0171 + 1.741 * lam - 0.745 * lam**2)
           * (0.558 * (1 - 0.392 * n ** -0.36) - 0.015)
           * (0.827 + 0.528 * p - 0.392 * p**2))
    P_f = 1.673 * n + 0.272 * n**2 + 0.0135 * n**3
    P_p = p * (0.206 * n**2 - 0.969 * n)
    dn = (H_U * eta * mfd - (P_f + P_p + K_B * n**3)) / (INERTIA * n)
    dmfd = (m_f - mfd) / tau_d
    dlamd = (lam - lamd) / tau_e
    dlam_s = (lamd - lam_s) / TAU_EGO
    return np.array([dp, dT, dn, dmff, dlam_s, dmfd, dlamd]), m_ap / m_f
