"""Fault-size estimation judged on plants that are not the estimator's model.

`fdi.estimate_fault` keeps the nominal model (`EngineParams()`, `ModelOptions()`, the
model-calibrated feed-forward and the paper's PID) while the records come from plants
that differ from it (`PLANTS`):

- `exact_replay`: the estimator's own model and options (the "inverse crime"; the
  only mismatch is the noise the PID saw in the loop), labelled as such;
- `fleet`: a fleet member, each `FLEET_DISPERSION` field scaled by (1 + 0.03·z),
  z ~ N(0, 1), one draw per field and member (a vector field is scaled as a whole);
- `adiabatic`: `ModelOptions(pressure_form="adiabatic")`;
- `no_delay`: `ModelOptions(delay_mode="none")`;
- `sensor_lag`: first-order lags `SENSOR_LAG_S` on the speed, pressure and temperature
  sensors, acting on the true output, with the sensor fault's gain and the noise after
  the lag (as `SensorOptions` of the fleet work orders them); the ECU reads only the
  AFR, which is not lagged, so applying the lag to the recorded outputs is exact.

A trial is one Table 4 record (RAS throttle, noise 0.2 %, fresh seed) with every fault's
magnitude drawn as paper·U(0.5, 1.5); each fault is estimated in its own window, name
and window given, from both starts (`"replay"` and `"measured"`). Per plant, start and
fault: the relative error (mean and median of |error|, worst), the bias (mean signed
error, % of |true|) and the coverage of estimate ± 1.96σ.

The remedy (`inflate`): σ_r² = σ² + τ², τ² = max(mean(f̂²) − mean(σ²), 0) from the
estimates of each fault on *fault-free* records of the same kind of plant (true
magnitude 0; other seeds and fleet members than the scored trials), i.e. the spread
that mismatch alone puts on the estimate. It is fixed before the scored trials are seen.
"""

from __future__ import annotations

import math

import numpy as np

import mvem_jax as mj

DT = 0.1
N_RECORD = 2070
NOISE = 0.002
Z95 = 1.959963984540054  # scipy.stats.norm.ppf(0.975)
PLANTS = ("exact_replay", "fleet", "adiabatic", "no_delay", "sensor_lag")
STARTS = ("replay", "measured")
FLEET_DISPERSION = {"V_i": 0.03, "I_ac": 0.03, "m_at1": 0.03, "s_i": 0.03,
                    "friction": 0.03, "tau_f": 0.03, "k_b": 0.03}
"""Relative std of the fleet draw per `EngineParams` field (manifold volume, inertia,
throttle coefficient, volumetric-efficiency slope, friction, film time constant, load)."""
SENSOR_LAG_S = (0.05, 0.1, 1.0, 0.0)  # speed, pressure, temperature (thermocouple), AFR
MAGNITUDE_RANGE = (0.5, 1.5)  # true = paper · U(0.5, 1.5)


# ---------------------------------------------------------------------- statistics


def coverage(estimate, std, true, z: float = Z95) -> float:
    """Fraction of |estimate − true| ≤ z·std (the interval estimate ± z·std covers)."""
    e, s, t = (np.asarray(v, dtype=float) for v in (estimate, std, true))
    if e.shape != s.shape or e.shape != t.shape or e.size == 0:
        raise ValueError(f"estimate, std and true must share one non-empty shape; got "
                         f"{e.shape}, {s.shape}, {t.shape}")
    if np.any(~(s >= 0)):
        raise ValueError("std must be >= 0")
    return float(np.mean(np.abs(e - t) <= z * s))


def coverage_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Clopper–Pearson interval of a coverage k/n."""
    from scipy.stats import beta

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def mismatch_variance(estimates, stds) -> float:
    """τ² = max(mean(f̂²) − mean(σ²), 0) from estimates of a fault that is absent."""
    e, s = np.asarray(estimates, float), np.asarray(stds, float)
    if e.size == 0 or e.shape != s.shape:
        raise ValueError("estimates and stds must share one non-empty shape")
    return float(max(np.mean(e**2) - np.mean(s**2), 0.0))


def summarise(rows: list[dict], tau2: float | None = None) -> dict:
    """Error, bias and coverage of a list of estimate rows (true ≠ 0)."""
    est = np.array([r["estimate"] for r in rows])
    std = np.array([r["std"] for r in rows])
    true = np.array([r["true"] for r in rows])
    rel = 100.0 * (est - true) / np.abs(true)
    n = len(rows)
    k = int(np.sum(np.abs(est - true) <= Z95 * std))
    out = {"n": n, "mean_abs_rel_error_pct": float(np.mean(np.abs(rel))),
           "median_abs_rel_error_pct": float(np.median(np.abs(rel))),
           "worst_abs_rel_error_pct": float(np.max(np.abs(rel))),
           "bias_pct": float(np.mean(rel)),
           "coverage_95": k / n, "coverage_95_ci": coverage_interval(k, n),
           "rms_z": float(np.sqrt(np.mean(((est - true) / std) ** 2))),
           "median_std_rel_pct": float(np.median(100 * std / np.abs(true)))}
    if tau2 is not None:
        s_r = np.sqrt(std**2 + tau2)
        k_r = int(np.sum(np.abs(est - true) <= Z95 * s_r))
        out.update(coverage_95_inflated=k_r / n,
                   coverage_95_inflated_ci=coverage_interval(k_r, n),
                   tau=math.sqrt(tau2))
    return out


# -------------------------------------------------------------------------- plants


def member(fleet, i: int):
    """The `i`-th engine of a fleet (scalar fields)."""
    import jax

    return jax.tree.map(lambda x: x[i], fleet)


def _lag_run(coef, x):
    import jax

    from mvem_jax._sensors import lag_init, lag_step

    def step(memory, y):
        z, memory = lag_step(coef, memory, y)
        return memory, z

    return jax.lax.scan(step, lag_init(x[0]), x)[1]


def sensor_lag(y_true, tau_s, dt: float = DT):
    """The plant's first-order sensor lags (`mvem_jax.SensorOptions`' discretisation: exact
    for an output linear between samples, at rest at the first sample) on the true outputs
    (N, 4), τ per column (0: no lag). One compiled scan serves every record of a shape."""
    import jax
    import jax.numpy as jnp

    from mvem_jax._sensors import lag_coefficients

    x = jnp.asarray(y_true, jnp.float64)
    tau = np.asarray(tau_s, float)
    if tau.shape != (x.shape[1],) or np.any(tau < 0) or not np.all(np.isfinite(tau)):
        raise ValueError(f"tau_s must be {x.shape[1]} finite values >= 0, got {tau_s!r}")
    coef = lag_coefficients(tau, dt, x.dtype)
    return np.asarray(jax.jit(_lag_run)(coef, x))


def plant_of(name: str, key):
    """(EngineParams, ModelOptions, sensor lags) of plant `name`; `key` draws the fleet
    member."""

    if name not in PLANTS:
        raise ValueError(f"plant={name!r} is not one of {PLANTS}")
    P, opts, lag = mj.EngineParams(), mj.ModelOptions(), None
    if name == "fleet":
        P = member(mj.sample_fleet(key, 1, FLEET_DISPERSION), 0)
    elif name == "adiabatic":
        opts = mj.ModelOptions(pressure_form="adiabatic")
    elif name == "no_delay":
        opts = mj.ModelOptions(delay_mode="none")
    elif name == "sensor_lag":
        lag = SENSOR_LAG_S
    return P, opts, lag


def make_record(plant: str, key, controller, magnitudes: dict | None, *, n=N_RECORD,
                noise=NOISE, faults=None):
    """One closed-loop record of plant `plant` (Table 4 faults at `magnitudes`, or the
    `faults` given): dict with throttle, offset, y_meas, fuel, y_true, params."""
    import jax
    import jax.numpy as jnp

    import fdi
    from fdi._diagnosis._closed_loop_fwd import fault_activity, simulate_record

    k_plant, k_sched, k_noise = jax.random.split(key, 3)
    P, opts, lag = plant_of(plant, k_plant)
    sched = mj.make_schedule("prbs", k_sched, n)
    if faults is None:
        faults = (mj.no_faults() if magnitudes is None
                  else fdi.table4_faults(DT, magnitudes))
    act = fault_activity(DT * jnp.arange(n), faults.magnitude, faults.onset_s, faults.end_s)
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731 (one compiled rollout)
    rec = simulate_record(P, controller, sched.throttle_deg, jnp.zeros(n), act, f64(0.0),
                          f64(noise), k_noise, dt=DT, options=opts)
    y = np.asarray(rec.y_meas)
    if not np.all(np.isfinite(y)):
        raise RuntimeError(f"the {plant} plant's record is not finite")
    if lag is not None:
        from mvem_jax._measurement import sensor_factors

        # the lag on the true output, then the fault's gain and the same noise
        true = np.asarray(rec.y_true)
        gain = np.asarray(jax.vmap(sensor_factors)(act))
        y = sensor_lag(true, lag) * gain * (y / (true * gain))
    return {"throttle": sched.throttle_deg, "offset": jnp.zeros(n), "y_meas": y,
            "fuel": np.asarray(rec.fuel_kg_s), "y_true": np.asarray(rec.y_true),
            "params": P, "options": opts}


def draw_magnitudes(key) -> dict:
    import jax


    u = np.asarray(jax.random.uniform(key, (len(mj.FAULT_NAMES),), minval=MAGNITUDE_RANGE[0],
                                      maxval=MAGNITUDE_RANGE[1]))
    return {n: float(mj.PAPER_MAGNITUDES[n] * f) for n, f in zip(mj.FAULT_NAMES, u)}


# ------------------------------------------------------------------------ the study


def estimate_windows(P, ctrl, rec, mags: dict | None, start: str, **kw) -> list[dict]:
    """Each Table 4 fault estimated in its own window (name and window given) with the
    nominal model `P`; rows with estimate, std, true (0 where `mags` is None)."""
    import fdi
    from fdi._diagnosis._estimate import estimate_fault, replay_carries

    rows = []
    rep = (replay_carries(P, ctrl, rec["throttle"], fuel_offset_kg_s=rec["offset"], dt=DT)
           if start == "replay" else None)
    for name, k in fdi.TABLE4_ONSETS:
        extra = (dict(replay=rep) if start == "replay"
                 else dict(start="measured", fuel_kg_s=rec["fuel"], settle=20))
        est = estimate_fault(P, ctrl, rec["throttle"], rec["y_meas"], name, (k - 0.5) * DT,
                             (k + 49.5) * DT, dt=DT, fuel_offset_kg_s=rec["offset"],
                             **extra, **kw)
        rows.append({"fault": name, "start": start,
                     "true": 0.0 if mags is None else mags[name],
                     "estimate": float(est.magnitude), "std": float(est.magnitude_std),
                     "sigma": float(est.sigma), "success": bool(est.success)})
    return rows


def run_study(*, n_trials: int, n_calibration: int, seed: int = 0, plants=PLANTS,
              starts=STARTS, log=print) -> dict:
    """The estimation study: calibration of τ on fault-free records, then `n_trials`
    scored records per plant. Returns {"rows", "tau2", "summary", "config"}."""
    import time

    import jax


    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    rows, cal_rows = [], []
    tau2: dict = {}
    for plant in plants:
        t = time.perf_counter()
        ip = PLANTS.index(plant)  # a plant's seeds do not depend on the others run
        base = jax.random.key(900_000 + 10_000 * int(seed) + 1000 * ip)
        for j in range(n_calibration):  # fault-free: the spread mismatch alone causes
            rec = make_record(plant, jax.random.fold_in(base, 500 + j), ctrl, None)
            for s in starts:
                cal_rows += [dict(r, plant=plant, trial=j)
                             for r in estimate_windows(P, ctrl, rec, None, s)]
        for s in starts:
            for name in mj.FAULT_NAMES:
                rs = [r for r in cal_rows if (r["plant"], r["start"], r["fault"])
                      == (plant, s, name)]
                tau2[plant, s, name] = mismatch_variance([r["estimate"] for r in rs],
                                                         [r["std"] for r in rs])
        for j in range(n_trials):
            k = jax.random.fold_in(base, j)
            mags = draw_magnitudes(jax.random.fold_in(k, 1))
            rec = make_record(plant, jax.random.fold_in(k, 2), ctrl, mags)
            for s in starts:
                rows += [dict(r, plant=plant, trial=j)
                         for r in estimate_windows(P, ctrl, rec, mags, s)]
        log(f"  {plant}: {n_calibration} calibration + {n_trials} scored records "
            f"({time.perf_counter() - t:.1f} s)")
    summary: dict = {}
    for plant in plants:
        for s in starts:
            blk = {}
            for name in mj.FAULT_NAMES:
                rs = [r for r in rows if (r["plant"], r["start"], r["fault"])
                      == (plant, s, name)]
                blk[name] = summarise(rs, tau2[plant, s, name])
            rs = [r for r in rows if (r["plant"], r["start"]) == (plant, s)]
            allr = summarise(rs)
            est = np.array([r["estimate"] for r in rs])
            true = np.array([r["true"] for r in rs])
            s_r = np.sqrt(np.array([r["std"] for r in rs]) ** 2
                          + np.array([tau2[plant, s, r["fault"]] for r in rs]))
            k_r = int(np.sum(np.abs(est - true) <= Z95 * s_r))
            allr.update(coverage_95_inflated=k_r / len(rs),
                        coverage_95_inflated_ci=coverage_interval(k_r, len(rs)))
            blk["all"] = allr
            summary.setdefault(plant, {})[s] = blk
    return {"rows": rows, "calibration_rows": cal_rows,
            "tau": {f"{p}/{s}/{n}": math.sqrt(v) for (p, s, n), v in tau2.items()},
            "summary": summary,
            "config": {"n_trials": n_trials, "n_calibration": n_calibration,
                       "plants": list(plants), "starts": list(starts),
                       "fleet_dispersion": FLEET_DISPERSION,
                       "sensor_lag_s": dict(zip(mj.OUTPUT_NAMES,
                                                SENSOR_LAG_S)),
                       "magnitudes": f"paper x U{MAGNITUDE_RANGE}", "noise": NOISE,
                       "record": f"Table 4 sequence, {N_RECORD} samples, dt {DT} s, "
                                 "fresh seed (throttle, noise, member, magnitudes) per trial",
                       "estimator": "nominal EngineParams() and ModelOptions(), name and "
                                    "window given",
                       "inflation": "sigma_r^2 = sigma^2 + tau^2, tau^2 from fault-free "
                                    "records of the same plant kind (other seeds)"}}


def table(summary: dict, key: str = "all") -> str:
    """A printed table: per plant and start, error, bias and coverage (pooled faults)."""
    lines = [f"{'plant':<28}{'start':<10}{'n':>5}{'mean|e|%':>10}{'median%':>9}"
             f"{'worst%':>9}{'bias%':>8}{'cover':>7}{'infl.':>7}"]
    for plant, by_start in summary.items():
        label = plant + (" (exact replay)" if plant == "exact_replay" else "")
        for s, blk in by_start.items():
            v = blk[key]
            lines.append(f"{label:<28}{s:<10}{v['n']:>5}{v['mean_abs_rel_error_pct']:>10.2f}"
                         f"{v['median_abs_rel_error_pct']:>9.2f}"
                         f"{v['worst_abs_rel_error_pct']:>9.1f}{v['bias_pct']:>8.2f}"
                         f"{v['coverage_95']:>7.2f}{v.get('coverage_95_inflated', np.nan):>7.2f}")
    return "\n".join(lines)


def headline(summary: dict) -> dict:
    """Per plant and start (faults pooled): error, bias, coverage plain and inflated, and
    the lowest per-fault coverage; the exact-replay plant labelled as such."""
    out = {}
    for plant, by_start in summary.items():
        for s, blk in by_start.items():
            v = blk["all"]
            per = {k: w for k, w in blk.items() if k != "all"}
            worst = min(per, key=lambda k: per[k]["coverage_95"])
            out.setdefault(plant, {"label": "exact replay (the estimator's own model)"
                                   if plant == "exact_replay" else "mismatched plant"})[s] = {
                "mean_abs_rel_error_pct": v["mean_abs_rel_error_pct"],
                "median_abs_rel_error_pct": v["median_abs_rel_error_pct"],
                "worst_abs_rel_error_pct": v["worst_abs_rel_error_pct"],
                "bias_pct": v["bias_pct"], "coverage_95": v["coverage_95"],
                "coverage_95_inflated": v["coverage_95_inflated"],
                "lowest_fault_coverage": {"fault": worst,
                                          "coverage_95": per[worst]["coverage_95"]},
                "n": v["n"]}
    return out


def figure_coverage(path, summary: dict, start: str = "replay"):
    """Coverage of the 95 % intervals per plant and fault, plain and inflated."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    plants = list(summary)
    faults = [k for k in summary[plants[0]][start] if k != "all"]
    fig = Figure(figsize=(2.6 * len(plants), 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(plants), sharey=True, squeeze=False)[0]
    x = np.arange(len(faults))
    for ax, plant in zip(axes, plants):
        blk = summary[plant][start]
        ax.bar(x - 0.2, [blk[f]["coverage_95"] for f in faults], 0.4, label="plain σ")
        ax.bar(x + 0.2, [blk[f]["coverage_95_inflated"] for f in faults], 0.4,
               label="inflated")
        ax.axhline(0.95, color="k", lw=0.8)
        ax.axhline(0.90, color="k", lw=0.6, ls=":")
        ax.set_xticks(x, [f.replace("_sensor", "").replace("_", " ") for f in faults],
                      rotation=60, fontsize=7)
        ax.set_title(plant + (" (exact replay)" if plant == "exact_replay" else ""),
                     fontsize=8)
    axes[0].set_ylabel("coverage of ±1.96σ")
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"95 % interval coverage by plant (nominal estimator, start={start!r})")
    fig.savefig(path, dpi=110)
    return path
