"""python-control beside the MVEM's own closed loop, for the paper's PID and the tuned one.

The engine is linearised at an operating point (`mvem_jax.linearize`), discretised by
zero-order hold at the ECU rate and closed with the discrete PID and the feed-forward
slope; a small throttle step goes through three loops:

- python-control's (`control.interconnect` of the plant, C(z) and the feed-forward,
  `control.forced_response`);
- our own linear loop on the same linear model: the plant discretised by the matrix
  exponential (`scipy.linalg.expm`), the library's PID (`mvem_jax.pid_update`) stepped
  sample by sample;
- the MVEM's nonlinear closed loop (`mvem_jax.simulate_closed_loop`, minus the same run
  without the step, so that a slow drift cancels).

The loop the library runs: at t_k the ECU reads the AFR y_k, computes
fuel_k = FF(α_k) + K_p e_k + K_i Σ_{j≤k} e_j dt + K_d (e_k − e_{k−1})/dt with
e = AFR − setpoint, and holds (α_k, fuel_k) over [t_k, t_k + dt). Linearised:
δfuel_k = FF'·δα_k + C(z)·δAFR_k with C(z) = K_p + K_i dt z/(z − 1) + (K_d/dt)(z − 1)/z.
The margins are those of the AFR loop broken at the fuel command,
L(z) = −C(z)·P_fuel→AFR(z) (a lean error adds fuel).
"""

from __future__ import annotations

import numpy as np

OUTPUTS = ("speed", "pressure", "temperature", "afr")


def pid_tf(gains, dt: float):
    """The ECU's PID as a discrete transfer function C(z) (fuel per AFR error)."""
    import control

    kp, ki, kd = float(gains.kp), float(gains.ki), float(gains.kd)
    z = control.tf([1, 0], [1], dt)
    return kp + ki * dt * z / (z - 1) + (kd / dt) * (z - 1) / z


def _plant(lin, dt: float):
    import control

    return control.c2d(control.ss(np.asarray(lin.A), np.asarray(lin.B), np.asarray(lin.C),
                                  np.asarray(lin.D)), dt, method="zoh")


def closed_loop_system(lin, gains, ff_slope: float, dt: float):
    """The linear closed loop from δα to the four outputs, built with `control.interconnect`."""
    import control

    plant = _plant(lin, dt)
    plant = control.ss(plant.A, plant.B, plant.C, plant.D, dt, inputs=["alpha", "fuel"],
                       outputs=list(OUTPUTS), name="engine")
    pid = control.tf2ss(pid_tf(gains, dt))
    pid = control.ss(pid.A, pid.B, pid.C, pid.D, dt, inputs=["afr"], outputs=["u_pid"],
                     name="pid")
    ff = control.ss([], [], [], [[ff_slope]], dt, inputs=["alpha"], outputs=["u_ff"],
                    name="ff")
    add = control.summing_junction(inputs=["u_ff", "u_pid"], output="fuel", dt=dt)
    return control.interconnect([plant, pid, ff, add], inplist=["alpha"],
                                outlist=list(OUTPUTS), dt=dt)


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


def _refine(f, w, lo=0.5, hi=2.0, w_max=np.inf):
    """The root of f near w (brentq in [lo·w, min(hi·w, w_max)]), or w if not bracketed."""
    from scipy.optimize import brentq

    a, b = lo * w, min(hi * w, w_max)
    fa, fb = f(a), f(b)
    if not (np.isfinite(fa) and np.isfinite(fb)) or fa * fb > 0:
        return w
    return float(brentq(f, a, b, xtol=1e-14 * w, rtol=1e-12))


def loop_margins(lin, gains, dt: float, *, w_min: float = 1e-9) -> dict:
    """Gain and phase margins of L(z) = −C(z)·P_fuel→AFR(z) by `control.stability_margins`.

    Corrections to its raw answer, all recorded: a phase crossing it reports at
    ω < `w_min` is dropped (with an integrating PID |L| is unbounded at ω = 0, no finite
    gain margin is there); the Nyquist frequency π/dt, where L is real, counts as a phase
    crossing when L(−1) < 0 (python-control does not return that end point); the gain
    crossover is refined to |L| = 1 by a root search on python-control's frequency
    response of the state-space L (its estimate from the transfer-function polynomials
    is off by up to 1 % in |L| at the paper PID's 1e-3 rad/s).

    **Returns:** a JSON-ready dict: `phase_margin_deg`, `gain_margin_db` (None =
    infinite), `crossover_rad_s` (gain crossover), `phase_crossover_rad_s`, the raw
    python-control values.
    """
    import control

    plant = _plant(lin, dt)
    L = -pid_tf(gains, dt) * control.ss2tf(plant[3, 1])
    L_ss = -pid_tf(gains, dt) * plant[3, 1]

    def resp(w):
        return complex(np.ravel(L_ss(np.exp(1j * w * dt)))[0])

    gm, pm, _, wpc, wgc, _ = control.stability_margins(L, returnall=True)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(v, float)) for v in (gm, pm, wpc, wgc))
    crossings = [(float(g), float(w)) for g, w in zip(gm, wpc) if w >= w_min]
    w_nyq = np.pi / dt
    l_nyq = resp(w_nyq)
    if l_nyq.real < 0 and abs(l_nyq.imag) <= 1e-9 * max(abs(l_nyq.real), 1e-300):
        crossings.append((1.0 / abs(l_nyq.real), float(w_nyq)))
    g_best, w_best = min(crossings, default=(np.inf, np.nan))
    wc = pm_c = None
    if wgc.size:  # the first gain crossover (lowest frequency) is the loop's bandwidth
        wc = _refine(lambda w: np.log(abs(resp(w))), float(wgc.min()), w_max=w_nyq)
        pm_c = 180.0 + float(np.degrees(np.angle(resp(wc))))
    return {
        "phase_margin_deg": _finite(pm_c) if pm_c is not None else None,
        "gain_margin_db": _finite(20 * np.log10(g_best)) if np.isfinite(g_best) else None,
        "crossover_rad_s": _finite(wc) if wc is not None else None,
        "phase_crossover_rad_s": _finite(w_best),
        "gain_margin_note": "null = infinite (L never reaches -180 deg at a finite gain)"
        if not np.isfinite(g_best) else
        ("at the Nyquist frequency pi/dt" if w_best == w_nyq else ""),
        "python_control_raw": {"gm": gm.tolist(), "pm_deg": pm.tolist(),
                               "wpc_rad_s": wpc.tolist(), "wgc_rad_s": wgc.tolist()},
        "L_at_nyquist": [l_nyq.real, l_nyq.imag],
    }


def zoh(A, B, dt: float):
    """Zero-order-hold discretisation by one matrix exponential: (Φ, Γ)."""
    from scipy.linalg import expm

    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


def linear_loop_ours(lin, gains, ff_slope: float, dt: float, d_alpha) -> np.ndarray:
    """Our linear closed loop: δx_{k+1} = Φ δx_k + Γ (δα_k, δfuel_k), δy_k = C δx_k + D δu_k,
    δfuel_k from `mvem_jax.pid_update` on the AFR deviation (setpoint + δAFR_k) added to
    a feed-forward δα_k·FF'. Only valid for a loop without a direct fuel→AFR term.

    **Returns:** δy (N, 4).
    """
    import jax.numpy as jnp

    import mvem_jax as mj

    A, B, C, D = (np.asarray(m, float) for m in (lin.A, lin.B, lin.C, lin.D))
    if abs(D[3, 1]) > 0.0:
        raise ValueError("linear_loop_ours needs D[afr, fuel] = 0 (no algebraic loop)")
    Phi, Gam = zoh(A, B, dt)
    fuel0 = 1.0  # a positive base, so that the clamp at 0 never acts on the deviation
    st = mj.pid_init(jnp.float64)._replace(started=jnp.array(True))
    x = np.zeros(A.shape[0])
    out = []
    for a in np.asarray(d_alpha, float):
        y_afr = C[3] @ x + D[3, 0] * a
        fuel, st, _ = mj.pid_update(gains, st, gains.setpoint + y_afr,
                                    fuel0 + ff_slope * a, dt)
        u = np.array([a, float(fuel) - fuel0])
        out.append(C @ x + D @ u)
        x = Phi @ x + Gam @ u
    return np.asarray(out)


def _rel(a, b, peak) -> np.ndarray:
    return np.abs(a - b).max(0) / peak


def compare(gains, *, throttle_deg: float = 30.0, step_deg: float = 0.05, n: int = 200,
            step_at: int = 10, dt: float = 0.1, params=None, table=None) -> dict:
    """A small throttle step at `throttle_deg` through python-control's loop, ours on the
    same linear model, and the MVEM's nonlinear loop, with the PID `gains`.

    **Returns:** a JSON-ready dict: `max_rel_diff` (the worst of the two comparisons
    below), `rel_diff` {`control_vs_our_linear`, `control_vs_nonlinear`} each per output
    (max|δy_a − δy_b| / max|δy_mvem|), the margins (`loop_margins`), the traces.
    """
    import control
    import jax.numpy as jnp

    import mvem_jax as mj

    if not 0.0 < step_deg <= 1.0:
        raise ValueError(f"step_deg must be in (0, 1] deg, got {step_deg}")
    if not 1 <= step_at < n:
        raise ValueError(f"step_at must be in [1, n), got {step_at}")
    P = mj.EngineParams() if params is None else params
    table = mj.calibrate_feedforward(P) if table is None else table
    ctrl = mj.Controller(table, gains)
    fuel0 = float(table(jnp.asarray(throttle_deg)))
    ff_slope = (float(table(jnp.asarray(throttle_deg + step_deg))) - fuel0) / step_deg
    lin = mj.linearize(P, throttle_deg, fuel0)

    thr0 = np.full(n, throttle_deg)
    thr1 = thr0.copy()
    thr1[step_at:] += step_deg
    runs = [mj.simulate_closed_loop(P, ctrl, jnp.asarray(a), dt=dt) for a in (thr0, thr1)]
    dy_mvem = np.asarray(runs[1].y_true) - np.asarray(runs[0].y_true)
    d_alpha = thr1 - thr0

    sys = closed_loop_system(lin, gains, ff_slope, dt)
    resp = control.forced_response(sys, T=np.arange(n) * dt, U=d_alpha[None, :])
    dy_ctl = np.asarray(resp.outputs).T
    dy_ours = linear_loop_ours(lin, gains, ff_slope, dt, d_alpha)
    peak = np.abs(dy_mvem).max(0)
    rel_lin, rel_nl = _rel(dy_ctl, dy_ours, peak), _rel(dy_ctl, dy_mvem, peak)
    # what the PID does in this step: its share of the fuel deviation at the end
    pid_fuel = np.asarray(runs[1].controller.p + runs[1].controller.i
                          + runs[1].controller.d - runs[0].controller.p
                          - runs[0].controller.i - runs[0].controller.d)
    ff_fuel = ff_slope * step_deg
    margins = loop_margins(lin, gains, dt)
    return {
        "status": "ok",
        "pid": {"kp": float(gains.kp), "ti_s": float(gains.ti), "td_s": float(gains.td)},
        "phase_margin_deg": margins["phase_margin_deg"],
        "gain_margin_db": margins["gain_margin_db"],
        "crossover_rad_s": margins["crossover_rad_s"],
        "max_rel_diff": float(max(rel_lin.max(), rel_nl.max())),
        "rel_diff": {"control_vs_our_linear": dict(zip(OUTPUTS, map(float, rel_lin))),
                     "control_vs_nonlinear": dict(zip(OUTPUTS, map(float, rel_nl)))},
        "margins": margins,
        "operating_point": {"throttle_deg": throttle_deg, "fuel_kg_s": fuel0,
                            "outputs": dict(zip(OUTPUTS, map(float, np.asarray(lin.y0))))},
        "step_deg": step_deg, "dt_s": dt, "n_samples": n, "step_at_sample": step_at,
        "feedforward_slope_kg_s_per_deg": ff_slope,
        "pid_share_of_fuel_step_at_end": float(abs(pid_fuel[-1]) / abs(ff_fuel)),
        "afr_peak_deviation": float(np.abs(dy_mvem[:, 3]).max()),
        "afr_final_deviation": float(dy_mvem[-1, 3]),
        "closed_loop_poles_abs_max": float(np.abs(control.poles(sys)).max()),
        "traces": {"t_s": np.arange(n) * dt, "mvem": dy_mvem, "linear": dy_ctl,
                   "our_linear": dy_ours},
    }


def compare_controllers(*, n: int = 200, throttle_deg: float = 30.0,
                        margin_points_deg=(20.0, 30.0, 40.0)) -> dict:
    """`compare` for the paper's eq. 11 PID (`mvem_jax.paper_gains`) and the SIMC PI of
    `mvem_jax.tune_pid`, with the margins of both at `margin_points_deg` beside.

    **Returns:** `{"paper": ..., "tuned": ...}` (each as `compare`, with
    `margins_by_throttle_deg`); `tuned` also has `tune_pid` (its FOPDT fit).
    """
    import jax.numpy as jnp

    import mvem_jax as mj

    P = mj.EngineParams()
    table = mj.calibrate_feedforward(P)
    tuned, info = mj.tune_pid(P, table)
    out = {}
    for name, g in (("paper", mj.paper_gains()), ("tuned", tuned)):
        r = compare(g, n=n, throttle_deg=throttle_deg, params=P, table=table)
        r["margins_by_throttle_deg"] = {
            f"{a:g}": {k: v for k, v in loop_margins(
                mj.linearize(P, a, float(table(jnp.asarray(a)))), g, r["dt_s"]).items()
                if k in ("phase_margin_deg", "gain_margin_db", "crossover_rad_s")}
            for a in margin_points_deg}
        out[name] = r
    out["tuned"]["tune_pid"] = {k: (float(v) if not isinstance(v, str) else v)
                                for k, v in info.items()}
    return out
