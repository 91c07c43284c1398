"""Fault-size estimation judged on plants that are not the estimator's model.

`fdi.estimate_fault` keeps the nominal model (`EngineParams()`, `ModelOptions()`, the
model-calibrated feed-forward and the paper's PID) while the records come from the
library's plant variants (`PLANTS` = `mvem_jax.PLANT_NAMES`, built by
`mvem_jax.make_plant`; docs/engine.md, "Plant variants"): `nominal` is the estimator's
own model (the exact replay, the control, labelled as such), the others are engines the
model lacks (a fuel-film map, a slower EGO sensor, coloured noise, drift, the adiabatic
manifold, a 3 % parameter dispersion drawn per record by `Plant.sample_engine`, and
`mismatched`, which combines dispersion, film map, slow EGO and coloured noise). The
records come from `mvem_jax.simulate_closed_loop(plant=...)`, noise as that path draws it.

A trial is one Table 4 record (RAS throttle, noise 0.2 %, fresh seed) with every fault's
magnitude drawn as paper·U(0.5, 1.5); each fault is estimated in its own window, name
and window given, from both starts (`"replay"` and `"measured"`). Per kind, start and
fault: the relative error (mean and median of |error|, worst), the bias (mean signed
error, % of |true|) and the coverage of estimate ± 1.96σ.

The remedy (inflation): σ_r² = σ² + τ², τ² = max(mean(f̂²) − mean(σ²), 0) over the
estimates of each fault (per start) on *fault-free* records (true magnitude 0), i.e. the
spread that mismatch alone puts on the estimate. τ for a scored kind K is calibrated
**leave one kind out** (`calibration_kinds`): on the fault-free records of the other
mismatch kinds only, never the control `nominal`, never K's own records, and never a kind
that shares a departure (a `Plant` field) with K (so `mismatched` does not calibrate
`dispersion`, nor the reverse). All τ are fixed before any scored record is simulated.
The same-kind τ (K's own fault-free records, other seeds) is reported beside it as a
labelled reference, "oracle, same kind": it needs data of the very mismatch being scored.
"""

from __future__ import annotations

import math

import numpy as np

import mvem_jax as mj

DT = 0.1  # s
N_RECORD = 2070  # samples
NOISE = 0.002  # relative sensor noise (std)
Z95 = 1.959963984540054  # scipy.stats.norm.ppf(0.975)
PLANTS = tuple(mj.PLANT_NAMES)
CONTROL = "nominal"  # the estimator's own model: the exact replay
STARTS = ("replay", "measured")
MAGNITUDE_RANGE = (0.5, 1.5)  # true = paper · U(0.5, 1.5)
ORACLE = "oracle, same kind"
CONTROL_LABEL = "exact replay (the estimator's own model; control)"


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
    """τ² = max(mean(f̂²) − mean(σ²), 0) from estimates of a fault that is absent
    (units: the fault magnitude's, squared)."""
    e, s = np.asarray(estimates, float), np.asarray(stds, float)
    if e.size == 0 or e.shape != s.shape:
        raise ValueError("estimates and stds must share one non-empty shape")
    return float(max(np.mean(e**2) - np.mean(s**2), 0.0))


def shares_departure(a: str, b: str) -> bool:
    """Whether plant kinds `a` and `b` switch on a common `Plant` field (a composite such
    as `mismatched` shares every field of its parts)."""
    return bool(set(mj.PLANT_PRESETS[a]) & set(mj.PLANT_PRESETS[b]))


def calibration_kinds(kind: str, kinds=PLANTS) -> tuple[str, ...]:
    """The kinds of `kinds` whose fault-free records calibrate τ for the scored `kind`:
    all but the control, `kind` itself and the kinds sharing a departure with it."""
    if kind not in PLANTS:
        raise ValueError(f"plant={kind!r} is not one of {PLANTS}")
    return tuple(k for k in kinds if k not in (CONTROL, kind) and not shares_departure(k, kind))


def calibrate(cal_rows: list[dict], kinds, starts, faults, pool=calibration_kinds) -> dict:
    """τ² per (kind, start, fault) from fault-free rows (keys plant, start, fault,
    estimate, std): `{"leave_one_out": {...}, "same_kind": {...}, "pool": {kind: (calibration
    kinds)}}`; the leave-one-out τ² pools the rows of `pool(kind, calibrating kinds)`."""
    have = tuple(dict.fromkeys(r["plant"] for r in cal_rows))
    out: dict = {"leave_one_out": {}, "same_kind": {}, "pool": {}}
    for kind in kinds:
        src = pool(kind, have)
        if not src:
            raise ValueError(f"no calibration kind for {kind!r} among {have}")
        out["pool"][kind] = src
        for s in starts:
            for f in faults:
                out["leave_one_out"][kind, s, f] = _pooled_tau2(cal_rows, src, s, f)
                if kind in have:
                    out["same_kind"][kind, s, f] = _pooled_tau2(cal_rows, (kind,), s, f)
    return out


def _pooled_tau2(cal_rows, kinds, start, fault) -> float:
    rs = [r for r in cal_rows
          if r["plant"] in kinds and (r["start"], r["fault"]) == (start, fault)]
    return mismatch_variance([r["estimate"] for r in rs], [r["std"] for r in rs])


def _covered(est, std, true, tau2):
    s_r = np.sqrt(std**2 + tau2)
    k = int(np.sum(np.abs(est - true) <= Z95 * s_r))
    return k / est.size, coverage_interval(k, est.size)


def summarise(rows: list[dict]) -> dict:
    """Error, bias and coverage of a list of estimate rows (true ≠ 0); with the rows'
    `tau2` (leave one kind out) and `tau2_oracle` (same kind) also the inflated ones."""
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
    for key, name in (("tau2", "inflated"), ("tau2_oracle", "inflated_oracle_same_kind")):
        if all(key in r for r in rows):
            tau2 = np.array([r[key] for r in rows])
            c, ci = _covered(est, std, true, tau2)
            out[f"coverage_95_{name}"], out[f"coverage_95_{name}_ci"] = c, ci
            out["tau" if key == "tau2" else "tau_oracle_same_kind"] = float(
                np.sqrt(np.mean(tau2)))
    return out


# -------------------------------------------------------------------------- plants


def plant_of(name: str, key):
    """(EngineParams, Plant) of plant kind `name`; `key` draws the engine of a kind with
    a dispersion (`Plant.sample_engine`), the others run the nominal engine."""
    if name not in PLANTS:
        raise ValueError(f"plant={name!r} is not one of {PLANTS}")
    plant = mj.make_plant(name)
    params = plant.sample_engine(key) if plant.dispersion else mj.EngineParams()
    return params, plant


def make_record(plant: str, key, controller, magnitudes: dict | None, *, n=N_RECORD,
                noise=NOISE, faults=None):
    """One closed-loop record (`mvem_jax.simulate_closed_loop(plant=...)`, sample period
    `DT` s, relative noise `noise`) of plant kind `plant` with the Table 4 faults at
    `magnitudes` (`fdi.table4_faults`; None: fault-free), or the `faults` given. A dict:
    throttle [deg], offset [kg/s], y_meas, y_true (N, 4), fuel [kg/s], params, plant."""
    import jax
    import jax.numpy as jnp

    import fdi

    k_plant, k_sched, k_noise = jax.random.split(key, 3)
    P, pl = plant_of(plant, k_plant)
    throttle = mj.make_schedule("ras", k_sched, n).throttle_deg
    if faults is None:
        faults = (mj.no_faults() if magnitudes is None
                  else fdi.table4_faults(DT, magnitudes))
    offset = jnp.zeros(n)
    tr = mj.simulate_closed_loop(P, controller, throttle, fuel_offset_kg_s=offset, dt=DT,
                                 faults=faults, noise=noise, key=k_noise, plant=pl)
    y = np.asarray(tr.y_meas)
    if not (bool(tr.ok) and np.all(np.isfinite(y))):
        raise RuntimeError(f"the {plant} plant's record is not finite")
    return {"throttle": throttle, "offset": offset, "y_meas": y,
            "fuel": np.asarray(tr.fuel_kg_s), "y_true": np.asarray(tr.y_true),
            "params": P, "plant": pl}


def draw_magnitudes(key) -> dict:
    """Every Table 4 fault at paper·U(`MAGNITUDE_RANGE`)."""
    import jax

    u = np.asarray(jax.random.uniform(key, (len(mj.FAULT_NAMES),), minval=MAGNITUDE_RANGE[0],
                                      maxval=MAGNITUDE_RANGE[1]))
    return {n: float(mj.PAPER_MAGNITUDES[n] * f) for n, f in zip(mj.FAULT_NAMES, u)}


def base_key(kind: str, seed: int, offset: int = 900_000):
    """The key of kind `kind`'s records (independent of the other kinds run)."""
    import jax

    return jax.random.key(offset + 10_000 * int(seed) + 1000 * PLANTS.index(kind))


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
              calibration_plants=PLANTS, starts=STARTS, log=print) -> dict:
    """The estimation study. First `n_calibration` fault-free records of every kind in
    `calibration_plants` (besides `nominal`) and `plants`, and τ from them (leave one
    kind out, and the same-kind oracle); then `n_trials` scored records per kind of
    `plants`. Returns {"rows", "calibration_rows", "tau", "summary", "config"}."""
    import time

    import jax

    if not (0 < n_trials <= 500 and 0 < n_calibration <= 500):
        raise ValueError("n_trials and n_calibration must be in [1, 500]")
    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    cal_kinds = tuple(dict.fromkeys(
        [k for k in calibration_plants if k != CONTROL] + list(plants)))
    cal_rows = []
    for kind in cal_kinds:  # fault-free: the spread mismatch alone causes
        t = time.perf_counter()
        for j in range(n_calibration):
            rec = make_record(kind, jax.random.fold_in(base_key(kind, seed), 500 + j), ctrl,
                              None)
            for s in starts:
                cal_rows += [dict(r, plant=kind, trial=j)
                             for r in estimate_windows(P, ctrl, rec, None, s)]
        log(f"  {kind}: {n_calibration} fault-free calibration records "
            f"({time.perf_counter() - t:.1f} s)")
    cal = calibrate(cal_rows, plants, starts, mj.FAULT_NAMES)  # fixed from here on
    rows = []
    for kind in plants:
        t = time.perf_counter()
        for j in range(n_trials):
            k = jax.random.fold_in(base_key(kind, seed), j)
            mags = draw_magnitudes(jax.random.fold_in(k, 1))
            rec = make_record(kind, jax.random.fold_in(k, 2), ctrl, mags)
            for s in starts:
                rows += [dict(r, plant=kind, trial=j,
                              tau2=cal["leave_one_out"][kind, s, r["fault"]],
                              tau2_oracle=cal["same_kind"][kind, s, r["fault"]])
                         for r in estimate_windows(P, ctrl, rec, mags, s)]
        log(f"  {kind}: {n_trials} scored records ({time.perf_counter() - t:.1f} s)")
    summary: dict = {}
    for kind in plants:
        for s in starts:
            blk = {}
            for name in mj.FAULT_NAMES:
                blk[name] = summarise([r for r in rows if (r["plant"], r["start"],
                                                           r["fault"]) == (kind, s, name)])
            blk["all"] = summarise([r for r in rows if (r["plant"], r["start"]) == (kind, s)])
            summary.setdefault(kind, {})[s] = blk
    tau = {f"{p}/{s}/{n}": {"leave_one_out": math.sqrt(v),
                            "oracle_same_kind": math.sqrt(cal["same_kind"][p, s, n])}
           for (p, s, n), v in cal["leave_one_out"].items()}
    return {"rows": rows, "calibration_rows": cal_rows, "tau": tau, "summary": summary,
            "config": {"n_trials": n_trials, "n_calibration": n_calibration, "seed": seed,
                       "plants": list(plants), "calibration_plants": list(cal_kinds),
                       "starts": list(starts), "control": CONTROL,
                       "presets": {k: mj.make_plant(k).describe() for k in cal_kinds},
                       "magnitudes": f"paper x U{MAGNITUDE_RANGE}", "noise": NOISE,
                       "record": f"Table 4 sequence, {N_RECORD} samples, dt {DT} s, "
                                 "mvem_jax.simulate_closed_loop(plant=make_plant(kind)), "
                                 "fresh seed (throttle, noise, engine, magnitudes) per trial",
                       "estimator": "nominal EngineParams() and ModelOptions(), name and "
                                    "window given",
                       "inflation": "sigma_r^2 = sigma^2 + tau^2; tau^2 = max(mean(f^2) - "
                                    "mean(sigma^2), 0) over fault-free records, per start "
                                    "and fault, fixed before the scored records",
                       "tau_calibrated_on": {k: list(v) for k, v in cal["pool"].items()},
                       "tau_reference": f"{ORACLE}: the scored kind's own fault-free "
                                        "records (other seeds)"}}


def table(summary: dict, key: str = "all") -> str:
    """A printed table: per kind and start, error, bias and coverage (pooled faults):
    plain, inflated leave one kind out (`infl.`), inflated same kind (`oracle`)."""
    lines = [f"{'plant':<30}{'start':<10}{'n':>5}{'mean|e|%':>10}{'median%':>9}"
             f"{'worst%':>9}{'bias%':>8}{'cover':>7}{'infl.':>7}{'oracle':>7}"]
    for plant, by_start in summary.items():
        label = plant + (" (exact replay)" if plant == CONTROL else "")
        for s, blk in by_start.items():
            v = blk[key]
            lines.append(f"{label:<30}{s:<10}{v['n']:>5}{v['mean_abs_rel_error_pct']:>10.2f}"
                         f"{v['median_abs_rel_error_pct']:>9.2f}"
                         f"{v['worst_abs_rel_error_pct']:>9.1f}{v['bias_pct']:>8.2f}"
                         f"{v['coverage_95']:>7.2f}"
                         f"{v.get('coverage_95_inflated', np.nan):>7.2f}"
                         f"{v.get('coverage_95_inflated_oracle_same_kind', np.nan):>7.2f}")
    return "\n".join(lines)


def headline(summary: dict) -> dict:
    """Per kind and start (faults pooled): error, bias, coverage plain and inflated (leave
    one kind out; the same-kind oracle as a labelled reference), and the lowest per-fault
    coverage; the control labelled as the exact replay."""
    out = {}
    for plant, by_start in summary.items():
        for s, blk in by_start.items():
            v = blk["all"]
            per = {k: w for k, w in blk.items() if k != "all"}
            worst = min(per, key=lambda k: per[k]["coverage_95"])
            out.setdefault(plant, {"label": CONTROL_LABEL if plant == CONTROL
                                   else "mismatched plant"})[s] = {
                "mean_abs_rel_error_pct": v["mean_abs_rel_error_pct"],
                "median_abs_rel_error_pct": v["median_abs_rel_error_pct"],
                "worst_abs_rel_error_pct": v["worst_abs_rel_error_pct"],
                "bias_pct": v["bias_pct"], "coverage_95": v["coverage_95"],
                "coverage_95_inflated": v["coverage_95_inflated"],
                "reference": {"label": ORACLE, "coverage_95_inflated":
                              v["coverage_95_inflated_oracle_same_kind"]},
                "lowest_fault_coverage": {"fault": worst,
                                          "coverage_95": per[worst]["coverage_95"]},
                "n": v["n"]}
    return out


def figure_coverage(path, summary: dict, start: str = "replay"):
    """Coverage of the 95 % intervals per kind and fault: plain, inflated by τ of the
    other kinds (leave one out) and, as a reference, by τ of the same kind."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    plants = list(summary)
    faults = [k for k in summary[plants[0]][start] if k != "all"]
    fig = Figure(figsize=(2.4 * len(plants), 3.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(plants), sharey=True, squeeze=False)[0]
    x = np.arange(len(faults))
    for ax, plant in zip(axes, plants):
        blk = summary[plant][start]
        ax.bar(x - 0.2, [blk[f]["coverage_95"] for f in faults], 0.4, label="plain σ")
        ax.bar(x + 0.2, [blk[f]["coverage_95_inflated"] for f in faults], 0.4,
               label="inflated, τ of the other kinds")
        ax.plot(x + 0.2, [blk[f]["coverage_95_inflated_oracle_same_kind"] for f in faults],
                "k_", ms=9, label=f"inflated, τ {ORACLE}")
        ax.axhline(0.95, color="k", lw=0.8)
        ax.axhline(0.90, color="k", lw=0.6, ls=":")
        ax.set_xticks(x, [f.replace("_sensor", "").replace("_", " ") for f in faults],
                      rotation=60, fontsize=7)
        ax.set_title(plant + (" (exact replay)" if plant == CONTROL else ""), fontsize=8)
    axes[0].set_ylabel("coverage of ±1.96σ")
    axes[0].set_ylim(0, 1.05)
    axes[0].legend(fontsize=6)
    fig.suptitle(f"95 % interval coverage by plant kind (nominal estimator, start={start!r})")
    fig.savefig(path, dpi=110)
    return path
