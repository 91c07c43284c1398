"""`mvem-fdi reproduce`: the paper's pipeline end to end, every headline number on data no
choice was made on.

Stages: calibrate the feed-forward table -> closed-loop data on the batched kernel (long
runs: model training / validation / test seeds, band-shape runs, the Table 4 sequence and
its fresh realisations, as many fresh fault-free runs, unseen-magnitude sequences; short
runs: conformal calibration and hold-out runs, classifier runs over magnitudes and signs)
-> the independent RBF model by RLS (lags and width chosen on the validation seed, Table 5
on the test seed) -> residual bands (shape: quantile rule; scale: run-level conformal bound
for a per-sample FAR target, N-consecutive rule inside) -> the fault classifier (the
paper's fixed-magnitude one and multi-magnitude ones, chosen on validation runs) ->
detection and isolation -> metrics (docs/scoring.md: fault-free and no-grace FAR, clear time,
FIA, strict and plurality "isolated", robustness block, unseen magnitudes) -> figures,
`report.md`, `metrics.json`.

Protocol (stated again in the report): sample period 0.1 s for every data set (the
paper uses 0.1 s for the model data and 0.02 s for its fault data; one RBF model cannot
serve both, so we keep 0.1 s), sensor noise 0.2 % (relative std, all four sensors), model
trained and scored on noise-free outputs (the paper's MVEM data), detector on noisy ones.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

import fdi
import mvem_jax as mj

from . import _report

STAGES = (*fdi.TRAIN_STAGES, "detect and isolate test sequences", "score (docs/scoring.md)",
          "figures and report")


def _decide(det, clf, raw, filtered, thresholds):
    """Alarms and decisions of the detector `det` with other bands / classifier, from the
    residuals already computed (the model part of `diagnose` is shared)."""
    def one(e, f):
        a = fdi.detect(f, thresholds, det.n_consecutive).alarm
        iso = fdi.isolate(fdi.classify(clf, e), a, mu=det.mu, threshold=det.isolation_threshold)
        return a, iso.decision, iso.filtered

    a, d, sf = jax.jit(jax.vmap(one))(jnp.asarray(raw), jnp.asarray(filtered))
    return np.asarray(a), np.asarray(d), np.asarray(sf)


def main(*, quick: bool = False, seed: int = 0, out_dir="results",
         config: fdi.TrainConfig | None = None, controller: str | None = None,
         verbose: bool = True) -> dict:
    """Run the pipeline; write figures, `report.md` and `metrics.json` into `out_dir`.

    `controller` (`"paper"` or `"tuned"`, `mvem_jax.CONTROLLERS`) replaces the config's
    ECU PID when given.

    **Returns:** the metrics dict (also written to `out_dir/metrics.json`)."""
    jax.config.update("jax_enable_x64", True)
    out = mj.output_dir(out_dir)
    cfg = config or (fdi.TrainConfig.quick() if quick else fdi.TrainConfig())
    if controller is not None:
        cfg = dataclasses.replace(cfg, controller=controller)
    t_start = time.perf_counter()
    st = fdi.StageLog(STAGES, verbose)
    n_test = 1 + cfg.extra_seeds
    tr = fdi.train_detector(cfg, seed, progress=st, n_test=n_test)
    plan, role, trajs, labels = tr.plan, tr.role, tr.trajs, tr.labels
    model, thresholds, table, cl = tr.model, tr.thresholds, tr.table, tr.closed_loop
    det, W, G = tr.detector, cfg.warmup, cfg.grace

    st.start(STAGES[6])
    test_idx = [role[f"test:{j}"] for j in range(n_test)]
    ff_idx = [role[f"ff:{j}"] for j in range(n_test)]
    unseen_idx = {k: [role[f"unseen:{k}:{j}"] for j in range(cfg.unseen_seeds)]
                  for k in fdi.UNSEEN}
    oor_idx = {k: [role[f"oor:{k}:{j}"] for j in range(cfg.out_of_range_seeds)]
               for k in fdi.OUT_OF_RANGE}
    every = (test_idx + ff_idx + [i for v in unseen_idx.values() for i in v]
             + [i for v in oor_idx.values() for i in v])
    pos = {i: n for n, i in enumerate(every)}
    raw, filt = tr.raw[every], tr.filtered[every]
    alarm, decision, scores_f = _decide(det, tr.classifier, raw, filt, thresholds)
    bands_alt = {"quantile (older rule)": tr.quantile_bands,
                 "paper (hand-chosen)": fdi.paper_thresholds(),
                 "conformal": tr.calibration.thresholds}
    alt = {n: _decide(det, tr.classifier, raw[:n_test], filt[:n_test], b)
           for n, b in bands_alt.items()}
    alt_ff = {n: _decide(det, tr.classifier, raw[n_test:2 * n_test], filt[n_test:2 * n_test],
                         b)[0] for n, b in bands_alt.items()}
    st.done()

    st.start(STAGES[7])

    def summ(j, g=G, a=None, d=None):
        i = every[j]
        return fdi.summarise_scenario(alarm[j] if a is None else a, labels[i], dt=cfg.dt,
                                      warmup=W, grace=g,
                                      decision=decision[j] if d is None else d)

    per_seed, per_seed_ng = [], []
    for j, i in enumerate(test_idx):
        s = summ(j)
        s["seed"] = plan[i][1]
        per_seed.append(s)
        per_seed_ng.append(summ(j, 0))
    ff = fdi.fault_free_far(alarm[n_test:2 * n_test], warmup=W)
    robust = fdi.robustness_block(per_seed, per_seed_ng, ff["per_run"])
    # the bounds' check: fresh runs of the calibration length (not design data)
    hold_idx = [tr.cal_role[f"hold:{i}"] for i in range(cfg.n_holdout)]
    a_hold = _decide(det, tr.classifier, tr.raw_cal[hold_idx], tr.filtered_cal[hold_idx],
                     tr.calibration.thresholds)[0]
    hold = fdi.fault_free_far(a_hold, warmup=W)
    hold_runs = int(np.sum(np.any(a_hold[:, W:], axis=1)))
    a_hold_q = _decide(det, tr.classifier, tr.raw_cal[hold_idx], tr.filtered_cal[hold_idx],
                       tr.quantile_bands)[0]
    # isolation on magnitudes and onsets no classifier saw, every classifier variant
    unseen, unseen_variants = {}, {}
    for name, clf in tr.classifiers.items():
        _, d_v, _ = _decide(det, clf, raw, filt, thresholds)
        res = {}
        for k, idx in unseen_idx.items():
            res[k] = fdi.pooled_isolation([summ(pos[i], d=d_v[pos[i]]) for i in idx])
        unseen_variants[name] = {k: v["fia"] for k, v in res.items()}
        if name == tr.classifier_chosen:
            unseen = res
    out_of_range = _out_of_range(tr, every, pos, oor_idx, test_idx, alarm, decision, scores_f)
    main_seq, main_ng = per_seed[0], per_seed_ng[0]
    band_cmp = {}
    for n in bands_alt:
        a_t = alt[n][0]
        seqs = [summ(j, a=a_t[j], d=alt[n][1][j]) for j in range(n_test)]
        band_cmp[n] = {
            "lower": np.asarray(bands_alt[n].lower).tolist(),
            "upper": np.asarray(bands_alt[n].upper).tolist(),
            "far_fault_free": fdi.fault_free_far(alt_ff[n], warmup=W)["far"],
            "far_table4_mean": float(np.mean([s["detection"]["false_alarm_rate"]
                                              for s in seqs])),
            "all_detected": bool(all(v["detected"] for s in seqs
                                     for v in s["detection"]["per_fault"].values())),
            "detected_paper_sequence": {f: v["detected"] for f, v in
                                        seqs[0]["detection"]["per_fault"].items()}}
    band_cmp["quantile (older rule)"]["far_holdout_short"] = fdi.fault_free_far(a_hold_q,
                                                                             warmup=W)["far"]
    settled = np.asarray(cl.y_meas[0, 19::20, 3])
    detection = dict(main_seq["detection"])
    detection["far_no_grace"] = main_ng["detection"]["false_alarm_rate"]
    detection["far_fault_free"] = ff["far"]
    detection["far_fault_free_worst_run"] = ff["worst"]
    detection["far_fault_free_protocol"] = (
        f"{ff['n_runs']} fault-free runs of fresh seeds x {cfg.n_samples} samples, after the "
        f"{W}-sample warm-up, no grace; design used other seeds")
    metrics = {
        "version": mj.__version__,
        "controller": cfg.controller,
        "seed": int(seed),
        "quick": bool(quick),
        "config": dataclasses.asdict(cfg),
        "feedforward": [{"throttle_deg": float(a), "fuel_kg_s": float(f), "afr": 14.7,
                         "gain_k": float(f / a), "paper_fuel_kg_s": pf,
                         "diff_pct": 100.0 * (float(f) - pf) / pf}
                        for a, f, pf in zip(np.asarray(table.angles_deg),
                                            np.asarray(table.fuel_kg_s), mj.PAPER_TABLE2_FUEL)],
        "closed_loop": {
            "afr_max_abs_error_settled": float(np.max(np.abs(settled - 14.7))),
            "afr_end_of_step": settled.tolist(),
            "first_step_overshoot_pct": float(
                100 * (np.max(np.asarray(cl.afr_instant[1])) / 14.7 - 1)),
            "protocol": "paper staircase 20..60 deg, model-calibrated table, "
                        f"{_PID_TEXT[cfg.controller]}; "
                        "settled = last sample of each 2-s step (EGO-sensor AFR); overshoot "
                        "= peak instantaneous AFR after an empty-fuel-film start",
        },
        "model": tr.model_info,
        "thresholds": {"lower": np.asarray(thresholds.lower).tolist(),
                       "upper": np.asarray(thresholds.upper).tolist(),
                       "units": "scaled modelling errors (eq. 14)",
                       "rule": cfg.band_rule,
                       "shape": f"quantile {cfg.quantile} of the pooled filtered residuals of "
                                f"{cfg.n_shape} fault-free runs plus {cfg.margin:.0%} margin, "
                                "per side" + (
                                    f"; each channel then widened to its largest held "
                                    f"exceedance over {cfg.n_width_runs} other fault-free "
                                    f"runs of {cfg.calibration_samples} samples "
                                    "(fdi.widen_to_run_maxima), so that no channel's tails "
                                    "set the others' scale" if cfg.n_width_runs else ""),
                       "calibration": dict(tr.calibration.summary(),
                                           far_holdout=hold["far"],
                                           n_holdout_runs=hold["n_runs"],
                                           holdout_runs_with_alarm=hold_runs,
                                           run_far_holdout=hold_runs / max(hold["n_runs"], 1),
                                           covers_run_samples=tr.calibration.run_length,
                                           covers_run_s=tr.calibration.run_length * cfg.dt,
                                           holdout_protocol="fresh fault-free runs of the "
                                           "calibration length, seeds no design step used"),
                       "comparison": band_cmp,
                       "paper": {"lower": np.asarray(fdi.paper_thresholds().lower).tolist(),
                                 "upper": np.asarray(fdi.paper_thresholds().upper).tolist()}},
        "detection": detection,
        "isolation": dict(main_seq["isolation"], hidden=tr.hidden_classifier,
                          classifier=tr.classifier_chosen,
                          validation_accuracy=tr.classifier_scores,
                          comparison=tr.classifier_comparison,
                          unseen=unseen, unseen_variants=unseen_variants,
                          unseen_protocol=(
                              "Table 4 sequences with every onset moved by "
                              f"{fdi.UNSEEN_SHIFT} samples and magnitudes x factor of Table 3 ("
                              + ", ".join(f"{k} {v:+g}" for k, v in fdi.UNSEEN.items())
                              + "; the leak keeps its sign), "
                              f"{cfg.unseen_seeds} fresh seeds each; no classifier trained "
                              "on these factors or onsets"),
                          dropped_classifier_runs=list(tr.dropped_runs),
                          out_of_range=out_of_range["kinds"],
                          unknown_rule=out_of_range["rule"]),
        "protocol": main_seq["protocol"],
        "seeds": [{"seed": s["seed"], "detection": s["detection"], "isolation": s["isolation"],
                   "far_no_grace": n["detection"]["false_alarm_rate"],
                   "far_fault_free": f}
                  for s, n, f in zip(per_seed, per_seed_ng, ff["per_run"])],
        "robustness": robust,
        "data_roles": fdi.data_roles(cfg, seed, n_test),
        "summary": _summary(per_seed, robust, ff),
    }
    st.done()

    st.start(STAGES[8])
    diag = _FigDiag(tr, every, alarm, decision, scores_f)
    figs = _report.write_figures(out, cfg, trajs, role, test_idx, diag, thresholds, model,
                                 table, cl, metrics)
    metrics["timings_s"] = dict(st.times, total=time.perf_counter() - t_start)
    metrics["figures"] = figs
    _report.write_report(out, cfg, metrics, figs)
    mj.write_json(out / "metrics.json", metrics)  # last: its presence marks a complete run
    st.done()
    if verbose:
        s = metrics["summary"]
        print(f"done in {metrics['timings_s']['total']:.1f} s: {s['n_sequences']} sequences, "
              f"all detected {s['all_detected']}, all isolated {s['all_isolated']}, "
              f"max FAR {s['max_far']:.4f}, fault-free FAR {s['far_fault_free']:.2e}, "
              f"mean FIA {s['mean_fia']:.3f}; wrote {out / 'report.md'} and "
              f"{out / 'metrics.json'}")
    return metrics


_PID_TEXT = {"paper": "eq. 11 PID", "tuned": "SIMC-tuned PI (mvem_jax.controller_gains)"}


def _out_of_range(tr, every, pos, oor_idx, test_idx, alarm, decision, scores_f) -> dict:
    """`isolation.out_of_range` (per kind) and the `unknown` rule's record."""
    cfg, tau = tr.config, tr.rejection_threshold
    times = cfg.dt * np.arange(cfg.n_samples)
    kinds = {}
    for kind, idx in oor_idx.items():
        j = [pos[i] for i in idx]
        faults = fdi.out_of_range_faults(kind, cfg.dt)
        in_force = np.asarray(jax.vmap(faults.in_force)(jnp.asarray(times)))
        d = np.asarray(fdi.reject_unknown(decision[j], scores_f[j], alarm[j], tau))
        kinds[kind] = dict(fdi.score_out_of_range(
            alarm[j], d, np.broadcast_to(in_force, (len(j), *in_force.shape)), dt=cfg.dt,
            warmup=cfg.warmup, grace=cfg.grace), seeds=[tr.plan[i][1] for i in idx])
    # the same rule on the in-distribution Table 4 sequences, for reference
    j = [pos[i] for i in test_idx]
    t4 = np.asarray(jax.vmap(fdi.table4_faults(cfg.dt).in_force)(jnp.asarray(times)))
    d = np.asarray(fdi.reject_unknown(decision[j], scores_f[j], alarm[j], tau))
    ref = fdi.score_out_of_range(alarm[j], d, np.broadcast_to(t4, (len(j), *t4.shape)),
                                 dt=cfg.dt, warmup=cfg.warmup, grace=cfg.grace)
    rule = {"threshold": tau if np.isfinite(tau) else None, "share_target": cfg.unknown_share,
            "table4_unknown_share": ref["unknown_share"], "table4_fia": ref["fia"],
            "rule": "while the detector alarms, the decision is 'unknown' when the largest "
                    "filtered classifier output over the fault classes (fdi.class_fit) is "
                    "below the threshold; the threshold is the share_target quantile of "
                    "that fit over the alarmed faulty samples of the classifier-choice "
                    "(validation) runs",
            "protocol": "per kind, fresh seeds (data_roles); episodes = stretches with a "
                        "fault in force (merged when closer than the grace window); "
                        "detection_probability = episodes with an alarm before the grace "
                        "window ends; fia = alarmed faulty samples decided as a fault in "
                        "force (either of a pair); unknown_share = the same samples "
                        "decided unknown (fdi.score_out_of_range); kinds: "
                        + "; ".join(f"{k}: {v}" for k, v in fdi.OUT_OF_RANGE.items())}
    return {"kinds": kinds, "rule": rule}


class _FigDiag:
    """The per-sample arrays the figures need, test sequences first (as `diagnose` gives)."""
    def __init__(self, tr, every, alarm, decision, scores_f):
        n = len(every)
        self.raw = tr.raw[every]
        self.filtered = tr.filtered[every]
        self.norm = np.sqrt(np.sum(self.filtered ** 2, axis=-1))
        self.alarm = alarm
        self.decision = decision
        self.scores_filtered = scores_f
        self.scores = np.stack([np.asarray(fdi.classify(tr.classifier, self.raw[j]))
                                for j in range(min(n, 1))])


def _summary(per_seed: list[dict], robust: dict, ff: dict) -> dict:
    det_ok = all(v["detected"] for s in per_seed for v in s["detection"]["per_fault"].values())
    iso_ok = all(v["isolated"] for s in per_seed for v in s["isolation"]["per_fault"].values())
    fars = [s["detection"]["false_alarm_rate"] for s in per_seed]
    accs = [np.nan if s["isolation"]["fia"] is None else s["isolation"]["fia"]
            for s in per_seed]
    return {"n_sequences": len(per_seed), "all_detected": bool(det_ok),
            "all_isolated": bool(iso_ok), "max_far": float(max(fars)),
            "mean_far": float(np.mean(fars)),
            "max_far_no_grace": robust["far_no_grace"]["worst"],
            "far_fault_free": ff["far"], "worst_far_fault_free": ff["worst"],
            "mean_fia": float(np.nanmean(accs)), "worst_fia": float(np.nanmin(accs)),
            "mean_isolation_accuracy": float(np.nanmean(accs))}

