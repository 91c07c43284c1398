"""Fault-size estimation after isolation (the paper's "fault diagnosis" step): how large
is the fault the detector has isolated, and (optionally) when did it start.

Given a record (throttle schedule, measured outputs), the isolated fault's name and its
window [onset, end), re-simulate the window with the differentiable closed-loop MVEM
(same controller, same throttle, noise-free: the noise realisation is unknown) and fit
the magnitude f (and the onset) by nonlinear least squares on the output-normalised
mismatch

    r_k,i = w_i · (y_model,k,i(f) − y_meas,k,i) / s_i,   s_i = mean_k |y_meas,k,i|,

with Optimistix (Levenberg–Marquardt by default, Gauss–Newton on request; Jacobians by
forward mode through `_closed_loop_fwd`). The sensors' noise is relative
(`mj.measure`), so every normalised residual carries about the same σ and the
Gauss–Newton matrix JᵀJ is a Fisher matrix: the reported covariance is
σ̂²·(JᵀJ)⁻¹ with σ̂² = ‖r‖²/(m − p) (m residuals, p unknowns), in the physical
coordinate (the magnitude; the solver works on z with f = c + h·tanh z inside the
bounds).

Where the model starts (`start`):
- `"replay"` (default): replay the record from its first sample with the healthy
  model: the steady state at the first measured throttle with the feed-forward fuel
  (how every closed-loop record of this project starts), the same throttle schedule
  and controller; the window is then re-simulated from the replayed state (engine,
  held input and PID) at its first sample. Exact for simulated records; earlier faults
  of the record are ignored (the Table 4 windows are 30 s apart, their effects gone).
- `"measured"`: start `settle` samples before the window from the measured outputs
  there (p_i, T_i, n, λ_s = AFR/L_th), the fuel film and the lag states at equilibrium
  for the recorded fuel command, and the PID integral solved from the recorded command;
  needs `fuel_kg_s`, the recorded fuel command. For data that the model does not
  replay (a real engine); the start's noise costs a little accuracy (see the tests).

Onset estimation is a profile over whole samples: the onset is resolved at the sample
instants (`mj.FaultSet`), so the loss is a staircase in it and a gradient sees nothing
(a relaxed, sub-sample ramp gets stuck at every sample boundary). Instead the magnitude
is fitted for each candidate first faulty sample within `lead` samples of the given one
(one `vmap`ped, compiled solve) over a common span, and the candidate of least cost wins;
its uncertainty is the half-width of the Δχ² ≤ 1 set of candidates (σ̂²-scaled), at
least the quantisation dt/√12.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

import mvem_jax as mj

from ._closed_loop_fwd import LoopCarry, fault_activity, rollout, simulate_record

STARTS = ("replay", "measured")
SOLVERS = ("levenberg_marquardt", "gauss_newton")
_MAG_LIMIT = mj.MAGNITUDE_RANGE[1]  # |f| within the range `mj.FaultSet` accepts
N_FAULTS = len(mj.FAULT_NAMES)


class FaultEstimate(eqx.Module):
    """Result of `estimate_fault`.

    **Fields:**
    - `fault`: the fault's name (static).
    - `magnitude`, `magnitude_std`: the estimate and its standard error [-].
    - `onset_s`, `onset_std`: the onset [s] (the given one, std NaN, unless estimated;
      an estimate is (k − ½)·dt for the first faulty sample k, Table 4's convention).
    - `covariance` (1, 1): σ̂²·(JᵀJ)⁻¹ of the magnitude (given the onset).
    - `sigma`: σ̂, the rms of the normalised residuals (≈ the relative sensor noise).
    - `cost`: ½‖r‖² at the solution; `steps`: solver steps; `success`: solver converged.
    - `y_model` (L, 4): the fitted model's measured outputs over the simulated span.
    - `span`: (first simulated sample, first fitted sample, end sample) (static).
    """

    fault: str = eqx.field(static=True)
    magnitude: Float[Array, ""]
    magnitude_std: Float[Array, ""]
    onset_s: Float[Array, ""]
    onset_std: Float[Array, ""]
    covariance: Float[Array, "p p"]
    sigma: Float[Array, ""]
    cost: Float[Array, ""]
    steps: Array
    success: Array
    y_model: Float[Array, "L 4"]
    span: tuple[int, int, int] = eqx.field(static=True)

    def summary(self) -> dict:
        """Plain floats for JSON."""
        out = {"fault": self.fault, "magnitude": float(self.magnitude),
               "magnitude_std": float(self.magnitude_std), "sigma": float(self.sigma),
               "steps": int(self.steps), "success": bool(self.success),
               "span": list(self.span)}
        if np.isfinite(float(self.onset_std)):
            out.update(onset_s=float(self.onset_s), onset_std=float(self.onset_std))
        return out


# --------------------------------------------------------------------------- checks


def _check_fault(fault, decisions, n, k_on, k_end) -> int:
    if fault not in mj.FAULT_NAMES:
        raise ValueError(f"fault={fault!r} is not a fault the data can isolate; allowed "
                         f"names: {', '.join(mj.FAULT_NAMES)}")
    idx = mj.FAULT_NAMES.index(fault)
    if decisions is not None:
        dec = np.asarray(decisions)
        if dec.shape != (n,):
            raise ValueError(f"decisions must have shape ({n},) (one class per sample), got "
                             f"{dec.shape}")
        hits = int(np.sum(dec[k_on:k_end] == idx + 1))
        if hits == 0:
            seen = sorted({int(d) for d in dec[k_on:k_end]})
            raise ValueError(
                f"fault={fault!r} is not isolated in its window (samples {k_on}..{k_end - 1}"
                f"): the decisions there are only classes {seen} (class {idx + 1} is "
                f"{fault!r}); estimate the fault the detector isolated")
    return idx


def _bounded_start(name, start, bounds, limit=None):
    lo, hi = (float(b) for b in bounds)
    if not (lo < hi) or math.isnan(lo) or math.isnan(hi):
        raise ValueError(f"{name} bounds must satisfy lower < upper, got ({lo}, {hi})")
    if limit is not None and (lo < limit[0] or hi > limit[1]):
        raise ValueError(f"{name} bounds must lie within [{limit[0]}, {limit[1]}], got "
                         f"({lo}, {hi})")
    if start is None:
        if not lo < 0.0 < hi:
            raise ValueError(f"{name} bounds ({lo}, {hi}) exclude the default start 0; "
                             f"give a start inside them")
        start = 0.0
    start = float(start)
    if not lo < start < hi:
        raise ValueError(f"{name} bounds ({lo}, {hi}) exclude the start {start} (it must lie "
                         f"strictly inside)")
    return lo, hi, start


def _sample_of(t, t0, dt) -> int:
    """First sample k with t_k ≥ t (so a Table 4 onset (k − 0.5)·dt gives k)."""
    return int(math.ceil((t - t0) / dt - 1e-9))


# ------------------------------------------------------------------------ starting state


def _replay(params, controller, throttle, offset, t0, dt, integrator, options):
    n = throttle.shape[0]
    act = jnp.zeros((n, N_FAULTS), throttle.dtype)
    # noise 0 with a dummy key: the same compiled form as a noisy `simulate_record`
    rec = simulate_record(params, controller, throttle, offset, act, t0,
                          jnp.zeros((), throttle.dtype), jax.random.key(0), dt=dt,
                          integrator=integrator, options=options)
    return rec.carry


def replay_carries(params, controller, throttle_deg, *, fuel_offset_kg_s=None, dt=0.1,
                   t0=0.0, integrator=mj.Integrator(), options=mj.ModelOptions()) -> LoopCarry:
    """The healthy, noise-free closed loop replayed over a whole schedule: the carry
    (state, held input, PID) before each sample, (N,) leaves. Pass it to `estimate_fault`
    as `replay=` to reuse one replay for several windows of the same record."""
    thr = jnp.asarray(throttle_deg)
    dtype = jnp.result_type(params.p_a, thr)
    off = jnp.zeros(thr.shape, dtype) if fuel_offset_kg_s is None else jnp.asarray(
        fuel_offset_kg_s, dtype)
    return _replay(params, controller, thr.astype(dtype), off, jnp.asarray(t0, dtype),
                   float(dt), integrator, options)


def measured_carry(params, controller, throttle, fuel, offset, y_meas, k, dt,
                   options=mj.ModelOptions()) -> LoopCarry:
    """A starting carry at sample k ≥ 2 from the data: the measured p_i, T_i, n, λ_s at
    t_k, the fast states at equilibrium for the command held over [t_{k-1}, t_k), the
    PID's last error from the measured AFR at t_{k-1} and its integral solved from the
    recorded command there (exact when the command was not clamped)."""
    g = controller.gains
    a, u = throttle[k - 1], fuel[k - 1]
    y = y_meas[k]
    lam = y[3] / params.L_th
    x = params.x_film[0] + params.x_film[1] * a
    state = mj.EngineState(y[1], y[2], y[0] / 1000.0, x * u, lam, u, lam)
    e1, e2 = y_meas[k - 1, 3] - g.setpoint, y_meas[k - 2, 3] - g.setpoint
    base = controller.table(a) + offset[k - 1]
    pid_out = u - base - g.kp * e1 - g.kd * (e1 - e2) / dt
    ki = g.ki
    integral = jnp.where(ki > 0, pid_out / jnp.where(ki > 0, ki, 1.0), 0.0)
    if not controller.feedback:
        integral = jnp.zeros_like(integral)
    pid = mj.pid_init(y.dtype)._replace(integral=integral, e_prev=e1,
                                        started=jnp.array(True))
    return LoopCarry(state, mj.Inputs(a, u), pid)


# ------------------------------------------------------------------------------- the fit


def _squash(z, lo, hi):
    return 0.5 * (lo + hi) + 0.5 * (hi - lo) * jnp.tanh(z)


def _unsquash(x, lo, hi):
    return jnp.arctanh((x - 0.5 * (lo + hi)) / (0.5 * (hi - lo)))


class _Window(eqx.Module):
    """The least-squares problem over one window: data as array fields (no recompile for
    new data of the same shape), configuration static."""

    params: mj.EngineParams
    controller: mj.Controller
    carry0: LoopCarry
    throttle: jax.Array  # (L,) the simulated span
    offset: jax.Array
    y_meas: jax.Array  # (L, 4)
    mask: jax.Array  # (L,) 1 on the fitted samples
    norm: jax.Array  # (4,) weight / scale
    onehot: jax.Array  # (6,) the fault's column
    t_first: jax.Array
    end_s: jax.Array
    onset0: jax.Array
    lo: jax.Array
    hi: jax.Array
    dt: float = eqx.field(static=True)
    integrator: mj.Integrator = eqx.field(static=True)
    options: mj.ModelOptions = eqx.field(static=True)

    def model(self, x):
        """Measured outputs of the model over the span at x = (magnitude,)."""
        n = self.throttle.shape[0]
        times = self.t_first + self.dt * jnp.arange(n, dtype=self.throttle.dtype)
        act = fault_activity(times, self.onehot * x[0], self.onset0, self.end_s)
        rec, _ = rollout(self.params, self.controller, self.throttle, self.offset, act,
                         self.carry0, self.t_first, dt=self.dt, integrator=self.integrator,
                         options=self.options)
        return rec.y_meas

    def residuals(self, x):
        y = self.model(x)
        return ((y - self.y_meas) * self.norm * self.mask[:, None]).reshape(-1), y


def _resid_plain(problem: _Window, z):
    return problem.residuals(_squash(z, problem.lo, problem.hi))[0]


@eqx.filter_custom_jvp
def _resid_z(problem: _Window, z):
    return _resid_plain(problem, z)


@_resid_z.def_jvp
def _resid_z_jvp(primals, tangents):
    # The JVP as J·dz with J materialised by one forward pass: Levenberg–Marquardt and
    # Gauss–Newton linearise the residual and then transpose the linearisation for Jᵀr;
    # through a plain JVP that transposes the whole rollout (a reverse-mode compile as big
    # as a gradient's), with a matrix it is a matmul (as in mvem_jax._fit._api). Only z is
    # differentiated; the data are constants.
    problem, z = primals
    _, t_z = tangents
    def twice(v):
        r = _resid_plain(problem, v)
        return r, r

    jac, r = jax.jacfwd(twice, has_aux=True)(z)
    return r, jac @ t_z


def _fit_one(problem: _Window, x0, *, solver, rtol, atol, max_steps):
    if solver == "gauss_newton":
        sol_ = optx.GaussNewton(rtol=rtol, atol=atol)
    else:
        sol_ = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    z0 = _unsquash(x0, problem.lo, problem.hi)
    sol = optx.least_squares(lambda z, p: _resid_z(p, z), sol_, z0, args=problem,
                             options={"jac": "fwd"}, max_steps=max_steps, throw=False)
    z = sol.value
    x = _squash(z, problem.lo, problem.hi)
    # The solver's last accepted linearisation is at z (dense, from `_resid_z_jvp`): reuse
    # it rather than compile another forward-mode rollout; chain rule to x = squash(z).
    info = sol.state.f_info
    dx_dz = 0.5 * (problem.hi - problem.lo) * (1.0 - jnp.tanh(z) ** 2)
    J = info.jac.as_matrix() / dx_dz[None, :]
    return x, info.residual, J, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


_fit = eqx.filter_jit(_fit_one)


@eqx.filter_jit
def _fit_profile(problem: _Window, x0, onsets, **kw):
    """`_fit_one` for each candidate onset (the data shared), in one vmapped solve."""
    return jax.vmap(lambda o: _fit_one(eqx.tree_at(lambda w: w.onset0, problem, o), x0,
                                       **kw))(onsets)


def estimate_fault(
    params: mj.EngineParams,
    controller: mj.Controller,
    throttle_deg,
    y_meas,
    fault: str,
    onset_s: float,
    end_s: float = math.inf,
    *,
    dt: float = 0.1,
    t0: float = 0.0,
    fuel_offset_kg_s=None,
    fuel_kg_s=None,
    decisions=None,
    estimate_onset: bool = False,
    start: str = "replay",
    replay: LoopCarry | None = None,
    lead: int = 10,
    settle: int = 20,
    start_magnitude: float | None = None,
    bounds: tuple[float, float] = (-_MAG_LIMIT, _MAG_LIMIT),
    weights=None,
    min_samples: int = 5,
    solver: str = "levenberg_marquardt",
    rtol: float = 1e-8,
    atol: float = 1e-10,
    max_steps: int = 64,
    integrator: mj.Integrator = mj.Integrator(),
    options: mj.ModelOptions = mj.ModelOptions(),
) -> FaultEstimate:
    """Estimate the size (and optionally the onset) of an isolated fault.

    **Arguments:**
    - `params`, `controller`: the engine model and the ECU that produced the record.
    - `throttle_deg` (N,) [deg], `y_meas` (N, 4) (speed rpm, pressure bar, temperature K,
      AFR): the record at sample period `dt` from `t0`; `fuel_offset_kg_s` (N,) any
      known excitation on the fuel (default 0).
    - `fault`: the isolated fault's name (`mj.FAULT_NAMES`).
    - `onset_s`, `end_s` [s]: its window [onset, end) (samples onset ≤ t_k < end; an
      `end_s` past the record is cut at its end).
    - `fuel_kg_s` (N,): the recorded fuel command (needed for `start="measured"`).
    - `decisions` (N,) int: the detector's isolated class per sample; if given, the
      window must hold at least one sample isolated as `fault`.
    - `estimate_onset`: also estimate the onset, as the best first faulty sample within
      `lead` samples of the given one (and at least `min_samples` before the end); the
      fit then covers the `lead` samples before the given onset too.
    - `start`: `"replay"` or `"measured"` (see the module note); `replay`: a
      precomputed `replay_carries` of the same record; `settle`: samples simulated before
      the fitted span from a measured start.
    - `start_magnitude` (default 0) and `bounds` (within [−0.99, 0.99]) of the magnitude.
    - `weights` (4,): per-output weights on the normalised mismatch (default ones).
    - `min_samples`: the fewest samples the fitted window may hold.
    - `solver`: `"levenberg_marquardt"` or `"gauss_newton"`; `rtol`, `atol`, `max_steps`.

    **Returns:** a `FaultEstimate`.

    **Raises:** `ValueError` naming the argument for an unknown or not isolated fault,
    a window outside or too short for the record, bounds that exclude the start, bad
    shapes or options.
    """
    if start not in STARTS:
        raise ValueError(f"start={start!r} is not one of {STARTS}")
    if solver not in SOLVERS:
        raise ValueError(f"solver={solver!r} is not one of {SOLVERS}")
    dt, t0 = float(dt), float(t0)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0, got {dt}")
    thr = np.asarray(throttle_deg, dtype=float)
    y = np.asarray(y_meas, dtype=float)
    if thr.ndim != 1 or y.shape != (thr.shape[0], 4):
        raise ValueError(f"throttle_deg must be (N,) and y_meas (N, 4); got {thr.shape} and "
                         f"{y.shape}")
    if not (np.all(np.isfinite(thr)) and np.all(np.isfinite(y))):
        raise ValueError("throttle_deg and y_meas must be finite")
    n = thr.shape[0]
    for name, v in (("lead", lead), ("settle", settle), ("min_samples", min_samples)):
        if int(v) != v or v < (1 if name == "min_samples" else 0):
            raise ValueError(f"{name} must be a non-negative integer (min_samples ≥ 1), "
                             f"got {v!r}")
    t_last = t0 + (n - 1) * dt
    onset_s, end_s = float(onset_s), float(end_s)
    if not math.isfinite(onset_s) or onset_s <= t0 or onset_s > t_last:
        raise ValueError(f"onset_s={onset_s} lies outside the record: it must be in "
                         f"({t0}, {t_last}] s (after the first sample)")
    if not end_s > onset_s:
        raise ValueError(f"end_s={end_s} must be after onset_s={onset_s}")
    k_on = _sample_of(onset_s, t0, dt)
    k_end = min(n, _sample_of(end_s, t0, dt)) if math.isfinite(end_s) else n
    if k_end - k_on < min_samples:
        raise ValueError(
            f"the window [{onset_s}, {end_s}) s holds {k_end - k_on} samples of the record "
            f"(t = {t0}..{t_last} s, dt = {dt}); at least min_samples={min_samples} needed")
    idx = _check_fault(fault, decisions, n, k_on, k_end)
    k_res = k_on - (lead if estimate_onset else 0)
    k_first = k_res - (settle if start == "measured" else 0)
    need = 2 if start == "measured" else 0
    if k_first < need:
        raise ValueError(
            f"the window starts too early in the record: the fit needs {k_on - k_first} "
            f"samples before onset_s={onset_s} (lead/settle) and {need} more at the start, "
            f"but the onset is sample {k_on}; lower `lead`/`settle` or use a longer record")
    lo, hi, m0 = _bounded_start("magnitude", start_magnitude, bounds,
                                (-_MAG_LIMIT, _MAG_LIMIT))
    if weights is None:
        w = np.ones(4)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (4,) or np.any(~np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise ValueError(f"weights must be 4 finite values ≥ 0, not all 0; got {weights!r}")

    dtype = jnp.result_type(params.p_a, thr)
    thr_j = jnp.asarray(thr, dtype)
    off = (jnp.zeros(n, dtype) if fuel_offset_kg_s is None
           else jnp.asarray(fuel_offset_kg_s, dtype))
    if off.shape != (n,):
        raise ValueError(f"fuel_offset_kg_s must have shape ({n},), got {off.shape}")
    y_j = jnp.asarray(y, dtype)
    if start == "replay":
        if replay is None:
            replay = _replay(params, controller, thr_j, off, jnp.asarray(t0, dtype), dt,
                             integrator, options)
        elif jax.tree.leaves(replay)[0].shape[:1] != (n,):
            raise ValueError("replay must come from replay_carries of this record (N rows)")
        carry0 = jax.tree.map(lambda c: c[k_first], replay)
    else:
        if fuel_kg_s is None:
            raise ValueError("start='measured' needs fuel_kg_s, the recorded fuel command")
        fuel = jnp.asarray(fuel_kg_s, dtype)
        if fuel.shape != (n,):
            raise ValueError(f"fuel_kg_s must have shape ({n},), got {fuel.shape}")
        carry0 = measured_carry(params, controller, thr_j, fuel, off, y_j, k_first, dt,
                                options)

    sl = slice(k_first, k_end)
    mask = (np.arange(k_first, k_end) >= k_res).astype(float)
    scale = np.mean(np.abs(y[k_res:k_end]), axis=0)
    norm = jnp.asarray(w / scale, dtype)
    lo_v, hi_v, x0 = (jnp.asarray([v], dtype) for v in (lo, hi, m0))
    onehot = jnp.zeros(N_FAULTS, dtype).at[idx].set(1.0)
    end_eff = jnp.asarray(end_s if math.isfinite(end_s) else np.inf, dtype)
    problem = _Window(params, controller, carry0, thr_j[sl], off[sl], y_j[sl],
                      jnp.asarray(mask, dtype), norm, onehot,
                      jnp.asarray(t0 + k_first * dt, dtype), end_eff,
                      jnp.asarray(onset_s, dtype), lo_v, hi_v, dt, integrator, options)
    kw = dict(solver=solver, rtol=float(rtol), atol=float(atol), max_steps=int(max_steps))
    m_res = int(mask.sum()) * 4
    if estimate_onset:
        # candidate first faulty samples; duplicates at the clipped ends are harmless
        ks = np.clip(k_on + np.arange(-lead, lead + 1), k_res, k_end - min_samples)
        onsets = jnp.asarray(t0 + (ks - 0.5) * dt, dtype)  # Table 4's convention
        xs, rs, Js, oks, steps_all = _fit_profile(problem, x0, onsets, **kw)
        costs = 0.5 * np.sum(np.asarray(rs) ** 2, axis=1)
        b = int(np.argmin(costs))
        x, r, J, ok, steps = xs[b], rs[b], Js[b], oks[b], steps_all[b]
        sigma2_b = max(2.0 * costs[b] / max(m_res - 2, 1), np.finfo(float).tiny)
        inside = ks[2.0 * (costs - costs[b]) / sigma2_b <= 1.0]
        onset_est = jnp.asarray(onsets[b], dtype)
        onset_std = jnp.asarray(max(0.5 * (inside.max() - inside.min()) * dt,
                                    dt / math.sqrt(12.0)), dtype)
        p = 2
    else:
        x, r, J, ok, steps = _fit(problem, x0, **kw)
        onset_est, onset_std = jnp.asarray(onset_s, dtype), jnp.asarray(jnp.nan, dtype)
        p = 1
    if not np.any(np.asarray(J)[:, 0] != 0.0):
        raise ValueError(f"fault={fault!r} leaves no trace in the weighted outputs over the "
                         f"window (weights {w.tolist()}): its size cannot be estimated")
    # the fitted model's outputs, from the residuals where fitted (no extra rollout)
    y_mod = jnp.where(problem.mask[:, None] > 0,
                      problem.y_meas + r.reshape(-1, 4) / problem.norm, jnp.nan)
    sigma2 = jnp.sum(r**2) / max(m_res - p, 1)
    # σ̂²(JᵀJ)⁻¹ for the magnitude (given the onset, if that was profiled)
    cov = sigma2 * jnp.linalg.pinv(J.T @ J)
    return FaultEstimate(fault, x[0], jnp.sqrt(cov[0, 0]), onset_est, onset_std, cov,
                         jnp.sqrt(sigma2), 0.5 * jnp.sum(r**2), steps, ok, y_mod,
                         (k_first, k_res, k_end))
