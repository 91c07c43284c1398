"""Figures and the Markdown report of `mvem-fdi reproduce` (paper figure numbers kept)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import fdi  # noqa: E402
import mvem_jax as mj  # noqa: E402
from fdi import PAPER_TABLE5  # noqa: E402

OUT_LABELS = ("speed [rpm]", "pressure [bar]", "temperature [K]", "AFR [-]")
OUTPUTS = mj.OUTPUT_NAMES
CLASSES = fdi.FAULT_CLASSES


def _save(fig, out: Path, name: str, arrays: dict) -> str:
    mj.save_figure(fig, out / name, arrays)
    return name


def _shade_faults(ax, labels, t):
    for c in range(1, len(CLASSES)):
        on = np.flatnonzero(labels == c)
        if on.size:
            ax.axvspan(t[on[0]], t[on[-1]] + (t[1] - t[0]), color=f"C{c}", alpha=0.12, lw=0)


def write_figures(out, cfg, trajs, role, test_idx, diag, thresholds, model, table, cl,
                  metrics) -> dict[str, str]:
    figs = {}
    i0 = test_idx[0]
    t = np.asarray(trajs.time_s[i0])
    k = np.arange(t.size) + 1  # the paper counts samples from 1
    lab = np.asarray(trajs.label[i0])
    lo, hi = np.asarray(thresholds.lower), np.asarray(thresholds.upper)

    # Fig. 19: time distribution of the simulated faults (+ the throttle)
    fig, ax = plt.subplots(2, 1, figsize=(9, 4.5), sharex=True)
    ax[0].step(k, lab, where="post", color="k")
    ax[0].set_yticks(range(len(CLASSES)), CLASSES, fontsize=7)
    ax[0].set_title("Fig. 19: simulated faults of the test sequence (Table 4)")
    ax[1].plot(k, np.asarray(trajs.throttle_deg[i0]), lw=0.8)
    ax[1].set_ylabel("throttle [deg]")
    ax[1].set_xlabel("sample")
    figs["fig19"] = _save(fig, out, "fig19_fault_schedule.png",
                          {"sample": k, "label": lab, "throttle": trajs.throttle_deg[i0]})

    # Figs. 21-24: raw (scaled) prediction errors with the bands
    raw = np.asarray(diag.raw[0])
    fig, axs = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    order = (3, 2, 1, 0)  # the paper: AFR (21), temperature (22), pressure (23), speed (24)
    for a, i in zip(axs, order):
        _shade_faults(a, lab, k)
        a.plot(k, raw[:, i], lw=0.6)
        a.axhline(lo[i], color="r", lw=0.8, ls="--")
        a.axhline(hi[i], color="r", lw=0.8, ls="--")
        a.set_ylabel(f"e {OUTPUTS[i]}\n(scaled)")
    axs[0].set_title("Figs. 21-24: model prediction errors (raw, scaled) and detection bands")
    axs[-1].set_xlabel("sample")
    figs["fig21_24"] = _save(fig, out, "fig21_24_prediction_errors.png",
                             {"sample": k, "raw": raw, "lower": lo, "upper": hi})

    # Fig. 25: faults, filtered errors, epsilon
    filt = np.asarray(diag.filtered[0])
    fig, axs = plt.subplots(6, 1, figsize=(9, 10), sharex=True)
    axs[0].step(k, lab, where="post", color="k")
    axs[0].set_ylabel("(a) fault")
    for a, i, letter in zip(axs[1:5], order, "bcde"):
        _shade_faults(a, lab, k)
        a.plot(k, filt[:, i], lw=0.8)
        a.axhline(lo[i], color="r", lw=0.8, ls="--")
        a.axhline(hi[i], color="r", lw=0.8, ls="--")
        a.set_ylabel(f"({letter}) {OUTPUTS[i]}")
    axs[5].plot(k, np.asarray(diag.norm[0]), lw=0.8, color="k")
    axs[5].plot(k, np.asarray(diag.alarm[0]) * np.max(np.asarray(diag.norm[0])) * 1.05,
                lw=0.5, color="r", label="alarm")
    axs[5].set_ylabel("(f) ε")
    axs[5].legend(loc="upper right", fontsize=7)
    axs[0].set_title(f"Fig. 25: filtered prediction errors (μ = {cfg.filter_mu}) and ε (eq. 17)")
    axs[-1].set_xlabel("sample")
    figs["fig25"] = _save(fig, out, "fig25_filtered_errors.png",
                          {"sample": k, "filtered": filt, "norm": diag.norm[0],
                           "alarm": diag.alarm[0], "lower": lo, "upper": hi})

    # Figs. 26-37: classifier outputs, raw and filtered
    for kind, arr, fname in (("raw", diag.scores[0], "fig26_37_classifier_raw.png"),
                             ("filtered", diag.scores_filtered[0],
                              "fig26_37_classifier_filtered.png")):
        arr = np.asarray(arr)
        fig, axs = plt.subplots(7, 1, figsize=(9, 11), sharex=True)
        for c, a in enumerate(axs):
            _shade_faults(a, lab, k)
            a.plot(k, arr[:, c], lw=0.6, color=f"C{c}")
            a.axhline(cfg.isolation_threshold, color="r", lw=0.7, ls="--")
            a.set_ylabel(CLASSES[c], fontsize=7)
            a.set_ylim(-0.5, 1.5)
        axs[0].set_title(f"Figs. 26-37: classifier outputs ({kind}); isolation threshold "
                         f"{cfg.isolation_threshold}")
        axs[-1].set_xlabel("sample")
        figs[f"classifier_{kind}"] = _save(fig, out, fname, {"sample": k, "outputs": arr})

    # confusion matrix heat map (paper sequence)
    conf = np.array(metrics["isolation"]["confusion"], dtype=float)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    im = ax.imshow(np.nan_to_num(conf), vmin=0, vmax=1, cmap="Blues")
    for (r, c), v in np.ndenumerate(conf):
        if np.isfinite(v) and v > 0.005:
            ax.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=7,
                    color="w" if v > 0.5 else "k")
    ax.set_xticks(range(7), CLASSES, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(7), CLASSES, fontsize=7)
    ax.set_xlabel("true class")
    ax.set_ylabel("decided class")
    ax.set_title("P(decided | true), paper sequence")
    fig.colorbar(im, ax=ax, fraction=0.046)
    figs["confusion"] = _save(fig, out, "confusion_matrix.png", {"confusion": conf})

    # Figs. 14-17: model vs engine on the test seed's noise-free data (first 500 samples)
    iv = role["test_model"]

    yv = np.asarray(trajs.y_true[iv])
    yh = np.asarray(fdi.predict_independent(model, fdi.inputs_of(trajs)[iv], trajs.y_true[iv]))
    n = min(500, yv.shape[0])
    fig, axs = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for i, a in enumerate(axs):
        a.plot(np.arange(n) + 1, yv[:n, i], lw=0.9, label="engine (MVEM)")
        a.plot(np.arange(n) + 1, yh[:n, i], lw=0.9, ls="--", label="independent RBF model")
        a.set_ylabel(OUT_LABELS[i], fontsize=8)
    axs[0].legend(fontsize=7)
    axs[0].set_title("Figs. 14-17: engine vs free-run RBF model, test seed (noise-free)")
    axs[-1].set_xlabel("sample")
    figs["fig14_17"] = _save(fig, out, "fig14_17_model_vs_engine.png",
                             {"engine": yv[:n], "model": yh[:n]})

    # Table 2 and Table 5 comparisons
    ff = metrics["feedforward"]
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.6))
    a = [r["throttle_deg"] for r in ff]
    axs[0].plot(a, [1e3 * r["fuel_kg_s"] for r in ff], "o-", label="this model")
    axs[0].plot(a, [1e3 * r["paper_fuel_kg_s"] for r in ff], "x--", label="paper Table 2")
    axs[0].set_xlabel("throttle [deg]")
    axs[0].set_ylabel("fuel for AFR 14.7 [g/s]")
    axs[0].legend(fontsize=8)
    axs[0].set_title("Table 2")
    mae = metrics["model"]["mae_scaled"]
    x = np.arange(4)
    axs[1].bar(x - 0.2, [mae[o] or np.nan for o in OUTPUTS], 0.4,
               label=f"ours ({metrics['model']['training']}, mean of test seeds)")
    axs[1].bar(x + 0.2, [PAPER_TABLE5[o] for o in OUTPUTS], 0.4, label="paper Table 5")
    axs[1].set_yscale("log")
    axs[1].set_xticks(x, OUTPUTS)
    axs[1].set_ylabel("free-run MAE (scaled)")
    axs[1].legend(fontsize=8)
    axs[1].set_title("Table 5")
    figs["tables"] = _save(fig, out, "table2_table5.png",
                           {"ff": np.array([[r["throttle_deg"], r["fuel_kg_s"],
                                             r["paper_fuel_kg_s"]] for r in ff])})

    # Fig. 11/12: the staircase and the closed-loop AFR (steady and empty-film starts)
    fig, axs = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    tt = np.asarray(cl.time_s[0])
    axs[0].step(tt, np.asarray(cl.throttle_deg[0]), where="post")
    axs[0].set_ylabel("throttle [deg]")
    axs[0].set_title("Figs. 11-12: staircase throttle and closed-loop AFR")
    axs[1].plot(tt, np.asarray(cl.afr_instant[1]), lw=0.8, label="empty-film start (instant)")
    axs[1].plot(tt, np.asarray(cl.y_meas[0, :, 3]), lw=0.9, label="steady start (EGO sensor)")
    axs[1].axhline(14.7, color="k", lw=0.5, ls=":")
    pk = metrics["closed_loop"]["first_step_overshoot_pct"]
    axs[1].annotate(f"+{pk:.1f} %", (tt[np.argmax(np.asarray(cl.afr_instant[1]))],
                                     float(np.max(np.asarray(cl.afr_instant[1])))),
                    textcoords="offset points", xytext=(10, -5), fontsize=8)
    axs[1].set_ylabel("AFR")
    axs[1].set_xlabel("time [s]")
    axs[1].legend(fontsize=7)
    figs["fig11_12"] = _save(fig, out, "fig11_12_closed_loop.png",
                             {"t": tt, "throttle": cl.throttle_deg[0],
                              "afr_empty": cl.afr_instant[1], "afr_steady": cl.y_meas[0, :, 3]})
    return figs


def _fmt(v, nd=3):
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "**no**"
    return f"{v:.{nd}f}"


def _headline(w, m) -> None:
    """The headline numbers, all on data that no choice was made on."""
    d, r, cal = m["detection"], m["robustness"], m["thresholds"]["calibration"]
    w("## Headline numbers (fresh data only)\n")
    w(f"- **Fault-free FAR** {d['far_fault_free']:.2e} per sample "
      f"({d['far_fault_free_protocol']}); worst run {d['far_fault_free_worst_run']:.2e}.")
    run_b = cal.get("run_bound")
    run_txt = (f"P(any false alarm in a fault-free run of at most {cal['run_length_samples']} "
               f"samples) ≤ 1/(n + 1) = {run_b:.2e} (the bands are the calibration maximum); "
               f"measured on {cal['n_holdout_runs']} fresh runs of that length: "
               f"**{cal['holdout_runs_with_alarm']}** with a false alarm "
               f"({cal['run_far_holdout']:.2e}). " if run_b is not None else
               "no per-run statement (the bands are not the calibration maximum). ")
    w(f"- **Band bounds** (run length {cal['run_length_samples']} samples, "
      f"{cal['covers_run_s']:g} s): target {cal['target_far']:g}; per-sample bound "
      f"E[FAR] ≤ (c_max/m + 1)/(n + 1) = {cal['bound']:.2e} with the design count "
      f"c_max = {cal['design_count']}, n = {cal['n_calibration_runs']} calibration runs, "
      f"m = {cal['n_scored_per_run']} scored samples (realised design FAR "
      f"p̂ = {cal['design_far']:.2e}, scale α = {cal['scale']:.3f} on the band shape); "
      f"measured on the fresh runs: **{cal['far_holdout']:.2e}**. " + run_txt +
      "Both hold on average over calibration sets and new runs of the simulator's closed "
      "loop, for any dependence between the samples of a run; they are not conditional on "
      "this calibration set and do not reach longer runs, other engines or faulty "
      "sequences.")
    w(f"- Paper sequence: FAR {d['false_alarm_rate']:.4f} at grace "
      f"{m['protocol']['grace_samples']}, **no-grace FAR {d['far_no_grace']:.4f}**; "
      f"**FIA {_fmt(m['isolation']['fia'])}**.")
    w(f"\n### Robustness: {r['n_realisations']} realisations of the Table 4 sequence\n")
    w(r["protocol"] + ".\n")
    w("| figure | mean | worst |")
    w("|---|---|---|")
    for k, lab in (("far", "FAR (grace)"), ("far_no_grace", "FAR (no grace)"),
                   ("far_fault_free", "fault-free FAR"), ("fia", "FIA (worst = lowest)")):
        w(f"| {lab} | {_fmt(r[k]['mean'], 5)} | {_fmt(r[k]['worst'], 5)} |")
    w("\n| fault | detected | isolated | isolated (plurality) | clear time mean / worst [s] |")
    w("|---|---|---|---|---|")
    for n, v in r["per_fault"].items():
        w(f"| {n} | {v['detected']:.2f} | {v['isolated']:.2f} | "
          f"{v['isolated_plurality']:.2f} | {_fmt(v['clear_s']['mean'], 1)} / "
          f"{_fmt(v['clear_s']['worst'], 1)} |")
    iso = m["isolation"]
    w("\n### Isolation that generalises (unseen magnitudes and onsets)\n")
    w(iso["unseen_protocol"] + ".\n")
    w("| classifier | training | validation accuracy | "
      + " | ".join(f"FIA {k}" for k in next(iter(iso["unseen_variants"].values())))
      + " |")
    w("|---" * (3 + len(next(iter(iso["unseen_variants"].values())))) + "|")
    for n, v in iso["unseen_variants"].items():
        c = iso["comparison"][n]
        w(f"| {n}{' (chosen)' if n == iso['classifier'] else ''} | {c['training']} | "
          f"{max(c['validation_accuracy'].values()):.3f} | "
          + " | ".join(_fmt(x) for x in v.values()) + " |")
    w("\nChosen classifier, fraction of unseen sequences where each fault is detected / "
      "isolated:\n")
    kinds = list(iso["unseen"])
    w("| fault | " + " | ".join(kinds) + " |")
    w("|---" * (1 + len(kinds)) + "|")
    for n in next(iter(iso["unseen"].values()))["per_fault"]:
        w(f"| {n} | " + " | ".join(
            f"{iso['unseen'][k]['per_fault'][n]['detected']:.2f} / "
            f"{iso['unseen'][k]['per_fault'][n]['isolated']:.2f}" for k in kinds) + " |")
    _out_of_range(w, iso)
    w("\n### Which data chose what\n")
    for k, v in m["data_roles"].items():
        w(f"- {k}: {v}")
    w("")


def _out_of_range(w, iso) -> None:
    rule = iso["unknown_rule"]
    w("\n### Faults outside everything trained (`isolation.out_of_range`)\n")
    w(rule["protocol"] + ".\n")
    w(f"Isolation may answer `unknown`: {rule['rule']} (threshold {_fmt(rule['threshold'])}, "
      f"target share {rule['share_target']:g}; on the Table 4 sequences it says unknown on "
      f"{_fmt(rule['table4_unknown_share'])} of the alarmed faulty samples, FIA "
      f"{_fmt(rule['table4_fia'])}).\n")
    w("| kind | runs | episodes | detection probability | mean delay [s] | FIA | unknown "
      "share | FAR |")
    w("|---|---|---|---|---|---|---|---|")
    for k, v in iso["out_of_range"].items():
        w(f"| {k} | {v['n_runs']} | {v['n_episodes']} | {_fmt(v['detection_probability'])} | "
          f"{_fmt(v['mean_delay_s'], 1)} | {_fmt(v['fia'])} | {_fmt(v['unknown_share'])} | "
          f"{_fmt(v['far'], 4)} |")


def write_report(out: Path, cfg, m: dict, figs: dict) -> None:
    L = []
    w = L.append
    w("# mvem-fdi: reproduction of *Failure detection of closed-loop systems and application "
      "to SI engines*\n")
    w(f"Package version {m['version']}, seed {m['seed']}{' (quick mode)' if m['quick'] else ''}"
      f", controller `{m['controller']}`."
      " Every number below was computed by this run; `metrics.json` holds them all.\n")
    w("## Protocol\n")
    p = m["protocol"]
    w("- Engine: Hendricks MVEM (1.275 L parameter set of `docs/engine.md`), closed loop: "
      "model-calibrated feed-forward table + "
      + ("the paper's eq. 11 PID" if cfg.controller == "paper" else
         "the SIMC-tuned PI (`mvem_jax.controller_gains('tuned')`, a tight lambda loop)")
      + " on the EGO-sensor AFR, "
      f"sampled at {cfg.dt} s (every data set; the paper's 0.02 s fault data would need a "
      "second model).")
    w(f"- Sensor noise: {cfg.noise:.1%} relative std on all four sensors (the paper gives no "
      "level). Modelling data: RAS throttle in [20, 60]° plus a PRBS of "
      f"±{cfg.prbs_amplitude:g} kg/s on the fuel; {cfg.n_samples} samples.")
    tail = " plus a linear tail (y = Wφ + A·x + b)" if cfg.linear else ""
    w(f"- Model: {cfg.hidden} Gaussian units{tail}, regressors `{m['model']['spec']}`, "
      f"K-means centres, p-nearest width ×{m['model']['width_scale']:g}, RLS with "
      f"μ = {cfg.rls_mu}, P(0) = 1e8·I.")
    cal = m["thresholds"]["calibration"]
    w(f"- Residuals: scaled modelling errors (eq. 14 ranges), low-pass μ = {cfg.filter_mu} "
      f"(eq. 16); alarm after {cfg.n_consecutive} consecutive samples outside a band. Band "
      f"shape: {m['thresholds']['shape']}. Band scale ({m['thresholds']['rule']} rule): "
      f"chosen on {cal['n_calibration_runs']} other fault-free runs of "
      f"{cfg.calibration_samples} samples for a per-sample FAR target of "
      f"{cal['target_far']:g} "
      "with the N-consecutive rule inside the score (run-level split conformal; "
      "`fdi.conformal_bands`).")
    w(f"- Scoring (docs/scoring.md): per-sample rates, warm-up {p['warmup_samples']} samples, "
      "grace "
      f"{p['grace_samples']} samples after each fault window; detection window = fault window "
      "+ grace; isolation per event over the fault window.")
    w(f"- Classifier: 4 inputs (scaled raw modelling errors), 7 outputs, K-means centres, "
      f"p-nearest width, RLS μ = 1, P(0) = 1e5·I; variant and hidden units chosen on "
      f"validation runs: **{m['isolation']['classifier']}**, {m['isolation']['hidden']} units "
      "(see *Isolation that generalises*); outputs filtered like the residuals; isolation "
      f"threshold {cfg.isolation_threshold}.\n")

    w("## Table 2: feed-forward table\n")
    w("| throttle [deg] | gain k | fuel, this model [kg/s] | paper [kg/s] | diff % |")
    w("|---|---|---|---|---|")
    for r in m["feedforward"]:
        w(f"| {r['throttle_deg']:.0f} | {r['gain_k']:.4e} | {r['fuel_kg_s']:.7f} | "
          f"{r['paper_fuel_kg_s']:.7f} | {r['diff_pct']:+.2f} |")
    c = m["closed_loop"]
    w("\nClosed loop (staircase): AFR at the end of each step "
      + ", ".join(f"{v:.3f}" for v in c["afr_end_of_step"])
      + f"; max |AFR − 14.7| settled {c['afr_max_abs_error_settled']:.3f}; empty-film start "
      f"overshoot {c['first_step_overshoot_pct']:.1f} % (paper: about 38 %).\n")
    w(f"![closed loop]({figs['fig11_12']})\n")

    w("## Tables 3 and 4: faults and the test sequence\n")
    w("| fault | magnitude (signed fraction) | samples (1-based) |")
    w("|---|---|---|")

    for name, k in fdi.TABLE4_ONSETS:
        w(f"| {name} | {mj.PAPER_MAGNITUDES[name]:+.2f} | {k + 1}–{k + 50} |")
    w(f"\n![fault schedule]({figs['fig19']})\n")

    w("## Table 5: model accuracy (free-run MAE, scaled)\n")
    mm = m["model"]
    rls = mm["rls"]
    w(f"Model: `{mm['spec']}` lags, width factor ×{mm['width_scale']:g}, trained by "
      f"**{mm['training']}** on {mm['training_data']} (seed {mm['training_seed']}); choices "
      f"on seed(s) {mm['selection_seeds']}; every number below on the **test seeds "
      f"{mm['test_seeds']}** ({len(mm['test_seeds'])}), which no selection step or study "
      "used: the mean over them, and the worst seed; noise-free outputs unless the column "
      "says noisy.\n")
    w(f"| output | ours ({mm['training']}), mean | worst seed | RLS (`{rls['spec']}` "
      f"×{rls['width_scale']:g}), mean | RLS worst | ours, one-step (dependent) | "
      "ours, noisy test data |"
      + "".join(f" {k} |" for k in mm["variants"]) + " paper Table 5 |")
    w("|---" * (8 + len(mm["variants"])) + "|")

    def mf(v):
        return "diverged" if v is None else f"{v:.4f}"

    for o in OUTPUTS:
        w(f"| {o} | {mf(mm['mae_scaled'][o])} | {mf(mm['mae_scaled_worst'][o])} | "
          f"{mf(rls['mae_scaled'][o])} | {mf(rls['mae_scaled_worst'][o])} | "
          f"{mf(mm['mae_scaled_dependent'][o])} | {mf(mm['mae_scaled_noisy_test'][o])} |"
          + "".join(f" {mf(v[o])} |" for v in mm["variants"].values())
          + f" {PAPER_TABLE5[o]} |")
    worse = [o for o in OUTPUTS if mm["mae_scaled"][o] is None
             or mm["mae_scaled"][o] > PAPER_TABLE5[o]]
    w(f"\n{mm['protocol']}. The paper's text gives the AFR MAE as 0.0029 in section 4.3 and "
      "0.029 in Table 5. "
      + (f"Worse than the paper (mean over the test seeds) on: {', '.join(worse)}. " if worse
         else "Every output's mean is at or below the paper's figure. ") + "\n")
    g = mm.get("gradient_free_run")
    if g is not None:
        w(f"Gradient training: {g['method']} from the RLS candidate `{g['start']['spec']}` "
          f"×{g['start']['width_scale']:g}, horizons {g['horizons']} with "
          f"{g['iterations']} iterations, Charbonnier scale {g['l1_scale']}, output weights "
          f"{g['output_weights']}; kept iterate {g['best_iteration']} (validation seed).\n")
    w("| candidate (lags, width) | validation MAE speed / pressure / temperature / afr |")
    w("|---|---|")
    for c in mm["candidates"]:
        w(f"| {c['spec']} ×{c['width_scale']:g} | "
          + " / ".join(mf(c["mae_scaled_validation"][o]) for o in OUTPUTS) + " |")
    w(f"\n![model vs engine]({figs['fig14_17']})\n\n![tables]({figs['tables']})\n")

    _headline(w, m)

    w("## Detection and isolation\n")
    w("Per event on the paper sequence (seed 0 of the test sequence) and on the fresh seeds:\n")
    w("Isolated = more than half of the samples from the first alarm to the fault's end "
      "decided right (docs/scoring.md); *plurality* = the older, looser rule (most frequent "
      "decision over the alarmed samples). Clear = time from the fault's end until the alarm "
      "stays off for the rest of the grace window (– : not cleared within it).\n")
    w("| sequence | fault | detected | delay [s] | TDR | clear [s] | isolated | plurality | "
      "isolation delay [s] |")
    w("|---|---|---|---|---|---|---|---|---|")
    for j, s in enumerate(m["seeds"][:6]):
        for name, d in s["detection"]["per_fault"].items():
            iso = s["isolation"]["per_fault"][name]
            w(f"| {'paper' if j == 0 else 'seed ' + str(s['seed'])} | {name} | "
              f"{_fmt(d['detected'])} | {_fmt(d['delay_s'], 1)} | {_fmt(d['tdr'], 2)} | "
              f"{_fmt(d['clear_s'], 1)} | {_fmt(iso['isolated'])} | "
              f"{_fmt(iso['isolated_plurality'])} | {_fmt(iso['delay_s'], 1)} |")
    if len(m["seeds"]) > 6:
        w(f"\n(first 6 of {len(m['seeds'])} sequences; all in `metrics.json` and in the "
          "robustness block)\n")
    w("\n| sequence | FAR (grace) | FAR (no grace) | fault-free FAR | TDR | FIA |")
    w("|---|---|---|---|---|---|")
    for j, s in enumerate(m["seeds"]):
        d = s["detection"]
        w(f"| {'paper' if j == 0 else 'seed ' + str(s['seed'])} | "
          f"{d['false_alarm_rate']:.4f} | {s['far_no_grace']:.4f} | "
          f"{s['far_fault_free']:.2e} | {d['true_detection_rate']:.3f} | "
          f"{_fmt(s['isolation']['fia'])} |")
    w("\nBands compared on the same residuals and sequences (the paper's hand-chosen "
      "constants do not carry over to another model's residuals):\n")
    w("| bands | fault-free FAR | mean Table 4 FAR | all faults detected |")
    w("|---|---|---|---|")
    for n, b in m["thresholds"]["comparison"].items():
        w(f"| {n} | {b['far_fault_free']:.2e} | {b['far_table4_mean']:.4f} | "
          f"{_fmt(b['all_detected'])} |")
    w("")
    w(f"![prediction errors]({figs['fig21_24']})\n\n![filtered errors]({figs['fig25']})\n")
    w("### Isolation\n")
    w("Confusion matrix P(decided | true), paper sequence (columns = true class):\n")
    w("| decided \\ true | " + " | ".join(CLASSES) + " |")
    w("|---" * 8 + "|")
    for i, row in enumerate(m["isolation"]["confusion"]):
        w(f"| {CLASSES[i]} | " + " | ".join(_fmt(v, 2) for v in row) + " |")
    w(f"\n![confusion]({figs['confusion']})\n\n![classifier raw]({figs['classifier_raw']})\n\n"
      f"![classifier filtered]({figs['classifier_filtered']})\n")
    w("## Timings\n")
    w("| stage | s |")
    w("|---|---|")
    for k, v in m.get("timings_s", {}).items():
        w(f"| {k} | {v:.1f} |")
    text = "\n".join(L) + "\n"

    def write(tmp):
        Path(tmp).write_text(text)

    mj.atomic_write(out / "report.md", write)
