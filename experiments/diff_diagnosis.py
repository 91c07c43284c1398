"""Differentiable diagnosis: fault signatures by autodiff and fault-size estimation.

1. **Signature matrices** at the operating points 20, 30, 40, 50, 60°: relative change
   of each measured output per unit fault at the steady state (`jax.jacfwd` through the
   Newton steady state), and the window mean of the same along a closed-loop run at that
   throttle (PID on the measured AFR) together with the Jacobian of the independent RBF
   model's residuals (scaled units per unit fault). Each checked against central finite
   differences of the same function; heat maps with the check's error in the titles.
2. **Fault-size estimation** (`fdi._diagnosis._estimate.estimate_fault`): the paper's Table 4
   sequence (six 50-sample windows, RAS throttle 20–60°, sensor noise 0.2 %) on the main
   and fresh seeds, each fault estimated in its own window; and sweeps of magnitudes
   (negative ones too) placed in the same windows on fresh seeds. Estimated vs true with
   ±1σ error bars; the issue's target is 10 % relative error at the paper's magnitudes.

3. **Mismatched plants** (`experiments._diagnosis_mismatch`, `experiments._diagnosis_chain`):
   the same estimator (nominal model) on records of the library's plant variants
   (`mvem_jax.make_plant`: fuel-film map, slow EGO sensor, coloured noise, drift, adiabatic
   manifold, 3 % parameter dispersion, and their combination `mismatched`), with the
   `nominal` plant (the exact replay) beside them, labelled as such: error, bias and
   coverage of the stated 95 % intervals, plain and inflated by a mismatch term τ
   calibrated on fault-free records of the *other* mismatch kinds (leave one kind out; the
   same-kind τ beside it as a labelled oracle reference); the name- and window-free chain
   (the detector's alarms, searched over the whole record, and its classifier feed the
   estimator); and `mvem_jax.fit_parameters` on mismatched open-loop records (full mode
   only). Summaries in `metrics.json` under `mismatch`, the rows in `mismatch.json`.

Protocol: sample period 0.1 s (as `mvem-fdi reproduce`); records from the closed loop
with the model-calibrated feed-forward table and the paper's PID, noise 0.2 % relative on
all four sensors; the estimator knows the throttle schedule, the controller, the fault's
name and window, not the noise realisation (it simulates noise-free). Writes
`signatures.png`, `estimates.png`, `coverage.png`, `metrics.json`, `mismatch.json` and
`numbers.npz` into `out_dir`.
"""

from __future__ import annotations

import json
import time

import numpy as np

import mvem_jax as mj

ANGLES = (20.0, 30.0, 40.0, 50.0, 60.0)
DT = 0.1
N_RECORD = 2070  # the Table 4 length; every record shares it (one compiled rollout)
NOISE = 0.002
N_TRAJ = 100  # samples of each closed-loop signature run
TRAJ_ONSET_SAMPLE = 30
OUTPUTS = mj.OUTPUT_NAMES


def _sweep_magnitudes(paper: float, quick: bool) -> list[float]:
    base = [-0.1, 0.05] if quick else [-0.2, -0.1, 0.05, 0.2]
    extra = paper if paper not in base else 0.15
    return sorted(base + [extra])


# the mismatched-plant studies: (scored records per plant, fault-free calibration records,
# chain records per plant, fit records per plant; 0 = not run)
MISMATCH_SIZES = {True: (2, 1, 1, 0), False: (50, 20, 20, 20)}
CHAIN_PLANTS = {True: ("nominal",), False: ("nominal", "dispersion", "adiabatic", "mismatched")}


def main(*, quick: bool = False, seed: int = 0, out_dir="results/diff_diagnosis",
         verbose: bool = True, mismatch: bool = True, detector_dir=None) -> dict:
    """Run the studies; returns the metrics dict (also written to `metrics.json`).
    `mismatch=False` skips study 3; `detector_dir`: a saved detector (`fdi.save_detector`)
    for the chain instead of training one (`reproduce`'s quick configuration; with
    `quick`, its light variant, `_diagnosis_chain.train_detector`)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import fdi
    import mvem_jax as mj
    from fdi._diagnosis._closed_loop_fwd import fault_activity, simulate_record
    from fdi._diagnosis._estimate import estimate_fault, replay_carries
    from fdi._diagnosis._sensitivity import (
        signature_matrix_steady,
        signature_matrix_trajectory,
        steady_outputs,
    )
    out = mj.output_dir(out_dir)
    t_all = time.perf_counter()
    timings: dict[str, float] = {}

    def log(msg):
        if verbose:
            print(msg, flush=True)

    cpu = [time.process_time()]
    cpu_times: dict[str, float] = {}

    def lap(name, t):  # wall and CPU time per stage (compile time dominates)
        timings[name] = time.perf_counter() - t
        c = time.process_time()
        cpu_times[name] = c - cpu[0]
        log(f"  {name}: {timings[name]:.1f} s (CPU {cpu_times[name]:.1f} s)")
        cpu[0] = c

    P = mj.EngineParams()
    cfg = fdi.TrainConfig()
    t = time.perf_counter()
    ctrl = mj.default_controller(P)
    lap("feed-forward table", t)
    zeros = jnp.zeros(N_RECORD)

    def f64(x):
        return jnp.asarray(x, jnp.float64)

    def record(key, faults: mj.FaultSet, prbs_amplitude=0.0, noise=NOISE):
        """A closed-loop record as `fdi.run_scenario` makes it (same keys, same split)."""
        k_sched, k_noise = jax.random.split(key)
        sched = mj.make_schedule("prbs", k_sched, N_RECORD, amplitude_kg_s=prbs_amplitude)
        times = DT * jnp.arange(N_RECORD)
        act = fault_activity(times, faults.magnitude, faults.onset_s, faults.end_s)
        off = zeros if prbs_amplitude == 0 else sched.fuel_offset_kg_s
        # strongly typed scalars, as `replay_carries` passes them: one compiled rollout
        rec = simulate_record(P, ctrl, sched.throttle_deg, off, act, f64(0.0), f64(noise),
                              k_noise, dt=DT)
        return sched.throttle_deg, off, rec

    # ------------------------------------------------------------ 1. signatures
    log("signature matrices")
    t = time.perf_counter()
    angles = jnp.asarray(ANGLES)
    S_ad = np.asarray(signature_matrix_steady(P, angles, table=ctrl.table))
    # the check: central differences of the steady outputs, all 12 perturbations of one
    # operating point in one vmapped call
    h = 1e-5
    pm = jnp.concatenate([jnp.eye(6), -jnp.eye(6), jnp.zeros((1, 6))]) * h
    outs = jax.jit(jax.vmap(lambda a, f, m: steady_outputs(P, a, m, fuel_kg_s=f),
                            in_axes=(None, None, 0)))
    S_fd = []
    for a in ANGLES:
        y_pm = np.asarray(outs(a, ctrl.table(a), pm))  # rows +h e_j, -h e_j, 0
        S_fd.append(((y_pm[:6] - y_pm[6:12]) / (2 * h)).T / y_pm[12][:, None])
    S_fd = np.stack(S_fd)
    lap("steady signatures (AD + FD)", t)

    # the detector's independent model, trained as `reproduce` does (healthy data, fuel
    # PRBS, noise; RLS, width scale, hidden units of its Config)
    t = time.perf_counter()
    sr = fdi.seed_roles(seed, "diff_diagnosis")  # this study's own seeds
    thr_tr, off_tr, rec_tr = record(jax.random.key(sr["model_training"][0]), mj.no_faults(),
                                    cfg.prbs_amplitude, cfg.noise)
    u_tr = jnp.stack([thr_tr, rec_tr.fuel_kg_s], axis=-1)
    model = fdi.fit_narx_rls(u_tr, rec_tr.y_meas, cfg.hidden, cfg.spec,
                             key=jax.random.key(sr["keys"][0]), mu=cfg.rls_mu,
                             width_scale=cfg.width_scale, n_init=cfg.kmeans_restarts)
    det = fdi.Detector(model, fdi.Thresholds.symmetric(jnp.ones(4)), None, cfg.filter_mu)
    lap("independent model for the residuals", t)

    t = time.perf_counter()
    onset = (TRAJ_ONSET_SAMPLE - 0.5) * DT
    T_out, T_res, fd_out, fd_res = [], [], [], []
    for a in ANGLES:
        thr = jnp.full(N_TRAJ, a)
        kw = dict(onset_s=onset, detector=det)
        sig = signature_matrix_trajectory(P, ctrl, thr, **kw)
        # the check: central differences of the outputs and residuals, evaluated by the
        # same compiled program at magnitudes ±h·e_j (no second compile)
        at = [signature_matrix_trajectory(P, ctrl, thr, magnitudes=m, **kw) for m in pm[:12]]
        d_out = np.stack([(at[j].y_nominal - at[j + 6].y_nominal) / (2 * h)
                          for j in range(6)], -1) / np.asarray(sig.y_nominal)[:, :, None]
        d_res = np.stack([(at[j].residuals_nominal - at[j + 6].residuals_nominal) / (2 * h)
                          for j in range(6)], -1)
        T_out.append(np.asarray(sig.outputs))
        T_res.append(np.asarray(sig.residuals))
        fd_out.append(np.abs(np.asarray(sig.outputs_t) - d_out).max())
        fd_res.append(np.abs(np.asarray(sig.residuals_t) - d_res).max())
    T_out, T_res = np.stack(T_out), np.stack(T_res)
    lap("closed-loop signatures (AD + FD, 5 points)", t)
    fd_steady = np.abs(S_ad - S_fd).max(axis=(1, 2))

    # ----------------------------------------------------------- 2. estimation
    log("fault-size estimation")
    n_fresh = 1 if quick else 5
    seeds_t4 = list(sr["table4"][:1 + n_fresh])
    rows = []

    def estimate_record(thr, off, rec, mags: dict, kind: str, rec_seed: int):
        rep = replay_carries(P, ctrl, thr, fuel_offset_kg_s=off, dt=DT)
        for name, k in fdi.TABLE4_ONSETS:
            on, end = (k - 0.5) * DT, (k + 50 - 0.5) * DT
            t1 = time.perf_counter()
            est = estimate_fault(P, ctrl, thr, rec.y_meas, name, on, end, dt=DT,
                                 fuel_offset_kg_s=off, replay=rep)
            true = mags[name]
            rows.append({
                "kind": kind, "seed": rec_seed, "fault": name, "true": true,
                "estimate": float(est.magnitude), "std": float(est.magnitude_std),
                "rel_error_pct": 100.0 * (float(est.magnitude) - true) / abs(true),
                "z": (float(est.magnitude) - true) / float(est.magnitude_std),
                "sigma": float(est.sigma), "steps": int(est.steps),
                "success": bool(est.success), "paper_magnitude": true == mj.PAPER_MAGNITUDES[name],
                "fresh_seed": rec_seed != seeds_t4[0], "seconds": time.perf_counter() - t1})

    t = time.perf_counter()
    for s in seeds_t4:
        thr, off, rec = record(jax.random.key(s), fdi.table4_faults(DT))
        estimate_record(thr, off, rec, dict(mj.PAPER_MAGNITUDES), "table4", s)
    lap(f"Table 4 sequences ({len(seeds_t4)} seeds x 6 faults)", t)

    t = time.perf_counter()
    sweep = {n: _sweep_magnitudes(mj.PAPER_MAGNITUDES[n], quick) for n in mj.FAULT_NAMES}
    n_mag = len(next(iter(sweep.values())))
    n_sweep_seeds = 1 if quick else 2
    for j in range(n_mag):
        mags = {n: sweep[n][j] for n in mj.FAULT_NAMES}
        for r in range(n_sweep_seeds):
            s = sr["robustness"][10 * j + r]
            thr, off, rec = record(jax.random.key(s), fdi.table4_faults(DT, mags))
            estimate_record(thr, off, rec, mags, "sweep", s)
    lap(f"magnitude sweeps ({n_mag} magnitudes x {n_sweep_seeds} seeds x 6 faults)", t)

    if not quick:  # the onset too, on the fresh Table 4 seeds, from a start 5 samples early
        t = time.perf_counter()
        for s in seeds_t4[1:]:
            thr, off, rec = record(jax.random.key(s), fdi.table4_faults(DT))
            rep = replay_carries(P, ctrl, thr, dt=DT)
            for name, k in fdi.TABLE4_ONSETS:
                est = estimate_fault(P, ctrl, thr, rec.y_meas, name, (k - 5.5) * DT,
                                     (k + 49.5) * DT, dt=DT, replay=rep,
                                     estimate_onset=True, lead=10)
                rows.append({"kind": "onset", "seed": s, "fault": name,
                             "true": mj.PAPER_MAGNITUDES[name],
                             "estimate": float(est.magnitude),
                             "std": float(est.magnitude_std),
                             "rel_error_pct": 100.0 * (float(est.magnitude)
                                                       / mj.PAPER_MAGNITUDES[name] - 1),
                             "onset_s": float(est.onset_s),
                             "onset_error_samples": round((float(est.onset_s)
                                                           - (k - 0.5) * DT) / DT),
                             "fresh_seed": True, "paper_magnitude": True})
        lap("onset estimation (fresh Table 4 seeds)", t)

        # the start from the measured outputs (what real data would need), same seeds
        t = time.perf_counter()
        for s in seeds_t4[1:]:
            thr, off, rec = record(jax.random.key(s), fdi.table4_faults(DT))
            for name, k in fdi.TABLE4_ONSETS:
                est = estimate_fault(P, ctrl, thr, rec.y_meas, name, (k - 0.5) * DT,
                                     (k + 49.5) * DT, dt=DT, start="measured",
                                     fuel_kg_s=rec.fuel_kg_s, settle=20)
                true = mj.PAPER_MAGNITUDES[name]
                rows.append({"kind": "measured", "seed": s, "fault": name, "true": true,
                             "estimate": float(est.magnitude),
                             "std": float(est.magnitude_std),
                             "rel_error_pct": 100.0 * (float(est.magnitude) / true - 1),
                             "fresh_seed": True, "paper_magnitude": True})
        lap("measured start (fresh Table 4 seeds)", t)

    # ------------------------------------------------------------- summaries
    est_rows = [r for r in rows if r["kind"] in ("table4", "sweep")]
    per_fault = {}
    for name in mj.FAULT_NAMES:
        rs = [r for r in est_rows if r["fault"] == name]
        paper_fresh = [r for r in rs if r["paper_magnitude"] and r["fresh_seed"]]
        per_fault[name] = {
            "max_abs_rel_error_pct": max(abs(r["rel_error_pct"]) for r in rs),
            "max_abs_rel_error_pct_paper_fresh": max(abs(r["rel_error_pct"])
                                                     for r in paper_fresh),
            "rms_z": float(np.sqrt(np.mean([r["z"] ** 2 for r in rs]))),
            "n": len(rs), "n_paper_fresh": len(paper_fresh)}
    worst = max(v["max_abs_rel_error_pct_paper_fresh"] for v in per_fault.values())
    onset_rows = [r for r in rows if r["kind"] == "onset"]

    metrics = {
        "quick": bool(quick), "seed": int(seed),
        "protocol": {"dt_s": DT, "record_samples": N_RECORD, "noise": NOISE,
                     "controller": "model-calibrated feed-forward + paper PID (eq. 11)",
                     "window_samples": 50, "start": "replay (healthy model from the "
                     "record's first sample, then the window from the replayed state)",
                     "signature_run": f"{N_TRAJ} samples at constant throttle, faults from "
                     f"sample {TRAJ_ONSET_SAMPLE}, mean over the rest",
                     "residuals": "independent RBF model (reproduce's Config), raw "
                     "residual e = y - y_hat in training-range units"},
        "outputs": list(OUTPUTS), "faults": list(mj.FAULT_NAMES), "angles_deg": list(ANGLES),
        "signatures": {
            f"{a:g}": {"steady": S_ad[i].tolist(), "closed_loop_outputs": T_out[i].tolist(),
                       "residuals": T_res[i].tolist(),
                       "fd_max_abs_error": {"steady": float(fd_steady[i]),
                                            "closed_loop_outputs": float(fd_out[i]),
                                            "residuals": float(fd_res[i])}}
            for i, a in enumerate(ANGLES)},
        "estimation": {"rows": rows, "per_fault": per_fault,
                       "worst_rel_error_pct_paper_fresh": worst,
                       "target_pct": 10.0, "target_met": bool(worst < 10.0),
                       "sweep_magnitudes": sweep},
        "timings_s": timings,
    }
    measured_rows = [r for r in rows if r["kind"] == "measured"]
    if measured_rows:
        metrics["estimation"]["measured_start"] = {
            name: max(abs(r["rel_error_pct"]) for r in measured_rows if r["fault"] == name)
            for name in mj.FAULT_NAMES}
    if onset_rows:
        metrics["estimation"]["onset"] = {
            "max_abs_onset_error_samples": max(abs(r["onset_error_samples"])
                                               for r in onset_rows),
            "max_abs_rel_error_pct": max(abs(r["rel_error_pct"]) for r in onset_rows)}

    if mismatch:
        t = time.perf_counter()
        metrics["mismatch"], mm_rows = _mismatch(quick, seed, detector_dir, log)
        lap("mismatched plants (estimation, chain, fit)", t)

    t = time.perf_counter()
    _figure_signatures(out / "signatures.png", S_ad, T_out, T_res, fd_steady, fd_out, fd_res,
                       mj.FAULT_NAMES)
    _figure_estimates(out / "estimates.png", est_rows, mj.FAULT_NAMES, mj.PAPER_MAGNITUDES)
    np.savez(out / "numbers.npz", angles_deg=np.asarray(ANGLES), steady=S_ad, steady_fd=S_fd,
             closed_loop_outputs=T_out, residuals=T_res,
             est_fault=np.array([r["fault"] for r in est_rows]),
             est_true=np.array([r["true"] for r in est_rows]),
             est_value=np.array([r["estimate"] for r in est_rows]),
             est_std=np.array([r["std"] for r in est_rows]),
             est_kind=np.array([r["kind"] for r in est_rows]))
    lap("figures", t)
    metrics["timings_s"]["total"] = time.perf_counter() - t_all
    metrics["cpu_s"] = dict(cpu_times, total=time.process_time())
    with open(out / "metrics.json", "w") as fh:
        json.dump(metrics, fh, indent=1)
    log(_table(est_rows, per_fault, worst))
    if mismatch:
        from ._diagnosis_mismatch import figure_coverage

        with open(out / "mismatch.json", "w") as fh:
            json.dump(mm_rows, fh, indent=1, default=str)
        figure_coverage(out / "coverage.png", metrics["mismatch"]["estimation"]["summary"])
        log(_mismatch_tables(metrics["mismatch"]))
    log(f"wrote {out / 'signatures.png'}, {out / 'estimates.png'}, {out / 'metrics.json'}, "
        f"{out / 'numbers.npz'} ({metrics['timings_s']['total']:.1f} s)")
    return metrics


def _mismatch(quick, seed, detector_dir, log):
    """Study 3: (summaries for metrics.json, rows for mismatch.json)."""
    from . import _diagnosis_chain as dc
    from . import _diagnosis_mismatch as dm

    n_trials, n_cal, n_chain, n_fit = MISMATCH_SIZES[bool(quick)]
    log("mismatched plants: estimation with the nominal model")
    est = dm.run_study(n_trials=n_trials, n_calibration=n_cal, seed=seed, log=log)
    log("mismatched plants: name and window from the detector")
    if detector_dir is not None:
        import fdi

        det, _ = fdi.load_detector(detector_dir)
    else:
        det = dc.train_detector(seed, log=log, light=bool(quick))
    chain = dc.run_chain(det, plants=CHAIN_PLANTS[bool(quick)], n_trials=n_chain, seed=seed,
                         log=log)
    out = {"estimation": {k: est[k] for k in ("summary", "tau", "config")},
           "chain": {k: chain[k] for k in ("summary", "config")},
           "headline": dm.headline(est["summary"])}
    rows = {"estimation": est["rows"], "calibration": est["calibration_rows"],
            "chain": chain["rows"], "chain_false_alarms": chain["false_alarms"]}
    if n_fit:
        log("mismatched plants: parameter fitting")
        fit = dc.run_fit(n_trials=n_fit, n_samples=600, seed=seed, log=log)
        out["fit"] = {k: fit[k] for k in ("summary", "config")}
        rows["fit"] = fit["rows"]
    else:
        out["fit"] = {"skipped": "quick mode (one fit compiles for about 2 min on a CPU)"}
    return out, rows


def _mismatch_tables(mm) -> str:
    from ._diagnosis_chain import chain_table, fit_table
    from ._diagnosis_mismatch import table

    parts = ["fault-size estimation by plant kind (nominal estimator; faults pooled; "
             "cover = 95 % interval coverage; infl. = with tau of the other kinds; "
             "oracle = with tau of the same kind, a reference):",
             table(mm["estimation"]["summary"]),
             "name and window from the detector, alarms searched over the whole record "
             "(estimation given a right decision; false/rec = false-alarm episodes per "
             "record):",
             chain_table(mm["chain"]["summary"])]
    if "summary" in mm["fit"]:
        parts += ["parameter fitting (fit_parameters) on mismatched open-loop records:",
                  fit_table(mm["fit"]["summary"])]
    return "\n".join(parts)


def _table(rows, per_fault, worst) -> str:
    lines = [f"{'fault':<20}{'kind':<8}{'true':>7}  {'estimate ± std':>22}{'error %':>9}"]
    for r in rows:
        if r["paper_magnitude"] or r["kind"] == "sweep":
            lines.append(f"{r['fault']:<20}{r['kind']:<8}{r['true']:>7.3f}  "
                         f"{r['estimate']:>10.5f} ± {r['std']:.5f}{r['rel_error_pct']:>9.2f}")
    lines.append("max |error| % at the paper's magnitudes on fresh seeds: "
                 + ", ".join(f"{k} {v['max_abs_rel_error_pct_paper_fresh']:.2f}"
                             for k, v in per_fault.items()) + f"; worst {worst:.2f} %")
    return "\n".join(lines)


def _canvas(fig):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    return fig


def _figure_signatures(path, S, T_out, T_res, fd_s, fd_o, fd_r, faults):
    from matplotlib.figure import Figure

    short = ["n", "p", "T", "AFR"]
    fshort = ["n sens", "p sens", "T sens", "AFR sens", "leak", "inj"]
    rows = [("steady outputs (rel./unit fault)", S, fd_s),
            ("closed-loop outputs, window mean", T_out, fd_o),
            ("residuals (range units/unit fault)", T_res, fd_r)]
    fig = _canvas(Figure(figsize=(3.2 * S.shape[0], 9.0), layout="constrained"))
    axes = fig.subplots(3, S.shape[0])
    for i, (title, M, fd) in enumerate(rows):
        lim = float(np.max(np.abs(M))) or 1.0
        for j in range(S.shape[0]):
            ax = axes[i, j]
            im = ax.imshow(M[j], cmap="RdBu_r", vmin=-lim, vmax=lim)
            for (r, c), v in np.ndenumerate(M[j]):
                ax.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=6)
            ax.set_xticks(range(6), fshort, rotation=60, fontsize=7)
            ax.set_yticks(range(4), short, fontsize=7)
            ax.set_title(f"{ANGLES[j]:g}°: FD err {fd[j]:.1e}", fontsize=8)
        fig.colorbar(im, ax=axes[i, :].tolist(), shrink=0.8, label=title)
    fig.suptitle("Fault signatures ∂y/∂f by autodiff (columns: faults, rows: outputs)")
    fig.savefig(path, dpi=110)


def _figure_estimates(path, rows, faults, paper):
    from matplotlib.figure import Figure

    fig = _canvas(Figure(figsize=(15, 6.5), layout="constrained"))
    axes = fig.subplots(2, len(faults), sharex=True,
                        gridspec_kw={"height_ratios": [2, 1]})
    for i, name in enumerate(faults):
        top, bot = axes[0, i], axes[1, i]
        for kind, marker, colour in (("sweep", "o", "C0"), ("table4", "s", "C3")):
            rs = [r for r in rows if r["fault"] == name and r["kind"] == kind]
            if not rs:
                continue
            x = np.array([r["true"] for r in rs])
            y = np.array([r["estimate"] for r in rs])
            e = np.array([r["std"] for r in rs])
            label = "sweeps (fresh seeds)" if kind == "sweep" else "Table 4 sequence"
            top.errorbar(x, y, yerr=e, fmt=marker, ms=4, color=colour, capsize=3,
                         label=label)
            # the error in % of |true|, ±1σ (the bars above are too small to see)
            bot.errorbar(x, 100 * (y - x) / np.abs(x), yerr=100 * e / np.abs(x), fmt=marker,
                         ms=4, color=colour, capsize=3)
        top.plot([-0.25, 0.25], [-0.25, 0.25], "k:", lw=0.8)
        for ax in (top, bot):
            ax.axvline(paper[name], color="0.7", lw=0.8)
        bot.axhline(0.0, color="k", lw=0.6)
        bot.axhspan(-10, 10, color="C2", alpha=0.08)
        bot.set_ylim(-3, 3)
        top.set_title(name, fontsize=9)
        bot.set_xlabel("true magnitude")
    axes[0, 0].set_ylabel("estimate (±1σ)")
    axes[1, 0].set_ylabel("error, % of |true| (±1σ)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Fault-size estimation: estimated vs true (σ from σ̂²(JᵀJ)⁻¹; grey: the "
                 "paper's magnitude; target ±10 %)")
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/diff_diagnosis")
    ap.add_argument("--no-mismatch", action="store_true",
                    help="skip the mismatched-plant studies")
    ap.add_argument("--detector", default=None,
                    help="a saved detector folder for the chain (default: train one)")
    a = ap.parse_args()
    main(quick=a.quick, seed=a.seed, out_dir=a.out, mismatch=not a.no_mismatch,
         detector_dir=a.detector)
