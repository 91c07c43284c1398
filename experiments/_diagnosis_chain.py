"""Diagnosis without being told: the detector's alarm and the classifier's decision feed
the estimator; and parameter fitting (`mvem_jax.fit_parameters`) on mismatched plants.

**The chain** (`run_chain`): a Table 4 record of a plant kind (`_diagnosis_mismatch.PLANTS`,
the presets of `mvem_jax.make_plant`; magnitudes paper·U(0.5, 1.5)) goes through
`fdi.diagnose` with a detector trained on the nominal engine (`fdi.train_detector`,
quick configuration). The alarms are searched over the whole record, blind to the truth
(`alarm_episodes`): every alarm run, runs fewer than `QUIET` alarm-free samples apart
merged, is an episode starting at its first alarm sample k_a; its decided fault is the
most frequent non-zero decision over [k_a, k_a + `WINDOW`) (`decide`). Each decided
episode goes to the estimator with only these: the decided name, the window
[k_a, k_a + `WINDOW`) and `estimate_onset=True` over `LEAD` samples either side of k_a
(the record's fault duration is not used). Only the scoring looks at the truth
(`attribute`): an episode that starts within `SEARCH` samples from a true onset (at or
after it) is that fault's; a fault without one is missed, an episode without a fault is
a false alarm (and what the estimator says on it is reported). Reported: how often the
decision is right, the detection delay and the estimated onset's error (samples), the
estimation error and coverage given a right decision, what the estimator says when the
decision is wrong (its σ̂ against the right decisions'), and the false-alarm episodes.

**Fitting** (`run_fit`): an open-loop record (RAS throttle, nominal feed-forward + a
fuel PRBS, noise 0.2 %) of a plant, `FIT_NAMES` fitted from their nominal values by
multiple shooting; the other parameters stay nominal in the model. Plants
(`FIT_PLANTS`): `fitted_names_only` (an engine dispersed by 3 % in `FIT_NAMES` only: the
model can match it exactly, the exact-model reference), `dispersion` (the preset's
engine: V_i, s_i and friction differ too but are not fitted; k_b is not dispersed) and
`adiabatic` (the preset: nominal parameters, adiabatic manifold; the truth is the
nominal value). Reported per name: the error against the plant's true value and the
coverage of estimate ± 1.96·std_error.
"""

from __future__ import annotations

import numpy as np

from ._diagnosis_mismatch import (
    CONTROL,
    DT,
    NOISE,
    Z95,
    base_key,
    coverage_interval,
    draw_magnitudes,
    make_record,
    summarise,
)

SEARCH = 60  # samples after a true onset in which its episode may start (scoring only)
WINDOW = 30  # samples from the alarm given to the estimator
LEAD = 15  # onset candidates either side of the alarm
QUIET = 20  # alarm-free samples that separate two alarm episodes
FIT_NAMES = ("I_ac", "k_b", "m_at1", "tau_f")
FIT_PLANTS = ("fitted_names_only", "dispersion", "adiabatic")
FIT_DISPERSION = 0.03  # relative std of the fitted names in `fitted_names_only`


def alarm_episodes(alarm, quiet: int = QUIET) -> list[tuple[int, int]]:
    """`[(start, stop), ...]` of the alarm runs of a whole `(N,)` record, runs separated
    by fewer than `quiet` alarm-free samples merged (samples, stop exclusive)."""
    a = np.asarray(alarm, bool)
    if a.ndim != 1:
        raise ValueError(f"alarm must be an (N,) array; got {a.shape}")
    if not (isinstance(quiet, int) and quiet >= 1):
        raise ValueError(f"quiet must be an int >= 1, got {quiet!r}")
    import fdi

    # the log's events on a time axis in samples (dt = 1): gaps under `quiet` are merged
    n = a.size
    events = fdi.log_events(a, np.zeros(n, int), np.arange(n, dtype=float), 1.0,
                            merge_gap_s=float(quiet))
    return [(e.start, e.stop) for e in events]


def decide(decision, k_a: int, window: int = WINDOW) -> int:
    """The most frequent non-zero decision over [k_a, k_a + window) (0 if none; ties
    to the lower class)."""
    d = np.asarray(decision, int)
    if d.ndim != 1 or not 0 <= k_a < d.size:
        raise ValueError(f"need an (N,) decision and 0 <= k_a < N; got {d.shape}, {k_a}")
    seg = d[k_a:k_a + window]
    seg = seg[seg > 0]
    return int(np.argmax(np.bincount(seg))) if seg.size else 0


def attribute(starts, onsets, search: int = SEARCH) -> tuple[dict, list[int]]:
    """Scoring: `({fault index: episode index}, [false-alarm episode indices])`; a fault
    with onset k_on takes the first episode starting in [k_on, k_on + search)."""
    starts = [int(k) for k in starts]
    taken: dict[int, int] = {}
    for i, k_on in enumerate(onsets):
        hit = [e for e, k in enumerate(starts) if k_on <= k < k_on + search
               and e not in taken.values()]
        if hit:
            taken[i] = hit[0]
    return taken, [e for e in range(len(starts)) if e not in taken.values()]


def train_detector(seed: int = 0, log=print, light: bool = False):
    """The detector of `fdi.train_detector` in its quick configuration;
    `light`: with 200 calibration runs for a per-sample FAR of 5e-3 (instead of 1000
    for 1e-3) and 50 hold-out runs, for smoke runs."""
    import dataclasses
    import time

    import fdi

    cfg = fdi.TrainConfig.quick()
    if light:
        cfg = dataclasses.replace(cfg, n_calibration=200, target_far=5e-3, n_holdout=50)
    t = time.perf_counter()
    tr = fdi.train_detector(cfg, seed=seed)
    log(f"  detector trained (quick configuration{', light' if light else ''}, "
        f"{time.perf_counter() - t:.1f} s; classifier {tr.classifier_chosen})")
    return tr.detector


def _estimate(P, ctrl, rec, name, k_a):
    from fdi._diagnosis._estimate import estimate_fault

    n = len(rec["y_meas"])
    if k_a - LEAD < 1 or k_a + WINDOW > n:  # no room for the onset candidates
        return {"estimated": False}
    est = estimate_fault(P, ctrl, rec["throttle"], rec["y_meas"], name, (k_a - 0.5) * DT,
                         (k_a + WINDOW - 0.5) * DT, dt=DT, fuel_offset_kg_s=rec["offset"],
                         estimate_onset=True, lead=LEAD)
    return {"estimated": True, "estimate": float(est.magnitude),
            "std": float(est.magnitude_std), "sigma": float(est.sigma),
            "onset_sample": round(float(est.onset_s) / DT + 0.5)}


def run_chain(detector, *, plants, n_trials: int, seed: int = 0, log=print) -> dict:
    """The name- and window-free chain on `n_trials` Table 4 records per plant kind:
    {"rows" (one per true fault), "false_alarms" (one per unattributed episode),
    "summary", "config"}."""
    import time

    import jax
    import jax.numpy as jnp

    import fdi
    import mvem_jax as mj

    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    diag = jax.jit(fdi.diagnose)
    rows, false_alarms = [], []
    onsets = [k for _, k in fdi.TABLE4_ONSETS]
    for plant in plants:
        t = time.perf_counter()
        base = base_key(plant, seed, 800_000)
        for j in range(n_trials):
            k = jax.random.fold_in(base, j)
            mags = draw_magnitudes(jax.random.fold_in(k, 1))
            rec = make_record(plant, jax.random.fold_in(k, 2), ctrl, mags)
            u = jnp.stack([rec["throttle"], jnp.asarray(rec["fuel"])], -1)
            d = diag(detector, u, jnp.asarray(rec["y_meas"]))
            alarm, decision = np.asarray(d.alarm), np.asarray(d.decision)
            # blind to the truth: every episode of the record, decided and estimated
            eps = []
            for k_a, k_end in alarm_episodes(alarm):
                cls = decide(decision, k_a)
                ep = {"plant": plant, "trial": j, "alarm_sample": k_a, "alarm_stop": k_end,
                      "decided": mj.FAULT_NAMES[cls - 1] if cls else None}
                if cls:
                    ep.update(_estimate(P, ctrl, rec, ep["decided"], k_a))
                eps.append(ep)
            # scoring
            taken, spare = attribute([e["alarm_sample"] for e in eps], onsets)
            for i, (name, k_on) in enumerate(fdi.TABLE4_ONSETS):
                ep = eps[taken[i]] if i in taken else {}
                row = {"plant": plant, "trial": j, "fault": name, "true": mags[name],
                       "true_onset": k_on, "detected": i in taken,
                       "alarm_sample": ep.get("alarm_sample"),
                       "decided": ep.get("decided"), "right": ep.get("decided") == name}
                if ep.get("estimated"):
                    row.update({k: ep[k] for k in ("estimate", "std", "sigma")},
                               onset_error_samples=ep["onset_sample"] - k_on)
                rows.append(row)
            false_alarms += [eps[e] for e in spare]
        log(f"  chain on {plant}: {n_trials} records ({time.perf_counter() - t:.1f} s)")
    summary = {p: chain_summary([r for r in rows if r["plant"] == p],
                                [r for r in false_alarms if r["plant"] == p], n_trials)
               for p in plants}
    return {"rows": rows, "false_alarms": false_alarms, "summary": summary,
            "config": {"alarm_search": "whole record, blind to the truth (alarm_episodes)",
                       "quiet_samples": QUIET, "attribution_search_samples": SEARCH,
                       "window_samples": WINDOW, "onset_lead_samples": LEAD,
                       "n_trials": n_trials, "plants": list(plants)}}


def chain_summary(rows: list[dict], false_alarms: list[dict] | None = None,
                  n_records: int | None = None) -> dict:
    """Decision rate, delays, the estimates given right / wrong decisions and the false-
    alarm episodes (per record, decided ones, and how many of their intervals exclude 0)."""
    n = len(rows)
    det = [r for r in rows if r["detected"]]
    right = [r for r in rows if r["right"] and "estimate" in r]
    wrong = [r for r in rows if r.get("decided") and not r["right"]]
    out = {"n": n, "detected": len(det) / n, "right_decision": sum(r["right"] for r in rows) / n,
           "wrong_decision": len(wrong) / n,
           "undecided_or_missed": (n - sum(r["right"] for r in rows) - len(wrong)) / n,
           "median_detection_delay_samples": (float(np.median(
               [r["alarm_sample"] - r["true_onset"] for r in det])) if det else None)}
    if right:
        oe = np.array([r["onset_error_samples"] for r in right])
        out["onset_error_samples"] = {"median_abs": float(np.median(np.abs(oe))),
                                      "max_abs": int(np.max(np.abs(oe))),
                                      "within_3": float(np.mean(np.abs(oe) <= 3))}
        out["estimation_given_right"] = summarise(right)
        out["median_sigma_right"] = float(np.median([r["sigma"] for r in right]))
    wrong_est = [r for r in wrong if "sigma" in r]
    if wrong_est:
        out["median_sigma_wrong"] = float(np.median([r["sigma"] for r in wrong_est]))
    if wrong:
        out["wrong_pairs"] = sorted({f"{r['fault']}->{r['decided']}" for r in wrong})
    if false_alarms is not None:
        fa = [e for e in false_alarms if e.get("estimated")]
        out["false_alarms"] = {
            "episodes": len(false_alarms),
            "per_record": len(false_alarms) / n_records if n_records else None,
            "decided": sum(e["decided"] is not None for e in false_alarms),
            "estimated": len(fa),
            "interval_excludes_zero": sum(abs(e["estimate"]) > Z95 * e["std"] for e in fa),
            "first_alarm_samples": sorted({e["alarm_sample"] for e in false_alarms})[:20]}
    return out


def fit_truth(plant: str, key):
    """(true EngineParams, Plant or None) of a fit plant kind (`FIT_PLANTS`)."""
    import mvem_jax as mj

    if plant == "fitted_names_only":
        disp = mj.Plant(dispersion=tuple((n, FIT_DISPERSION) for n in sorted(FIT_NAMES)))
        return disp.sample_engine(key), None
    if plant in ("dispersion", "adiabatic"):
        pl = mj.make_plant(plant)
        return (pl.sample_engine(key) if pl.dispersion else mj.EngineParams()), pl
    raise ValueError(f"plant={plant!r} is not one of {FIT_PLANTS}")


def run_fit(*, n_trials: int, n_samples: int, seed: int = 0, plants=FIT_PLANTS,
            log=print) -> dict:
    """`mvem_jax.fit_parameters` on open-loop records (`n_samples` at `DT` s) of
    mismatched plants (`mvem_jax.simulate(plant=...)`)."""
    import time

    import jax

    import mvem_jax as mj
    from mvem_jax._fit._api import fit_parameters

    nominal = mj.EngineParams()
    table = mj.calibrate_feedforward(nominal)
    rows = []
    for plant in plants:
        ip = FIT_PLANTS.index(plant)
        t = time.perf_counter()
        for j in range(n_trials):
            k = jax.random.fold_in(jax.random.key(700_000 + 10_000 * int(seed) + 1000 * ip), j)
            k_p, k_thr, k_fuel, k_noise = jax.random.split(k, 4)
            truth, pl = fit_truth(plant, k_p)
            thr = mj.random_amplitude_sequence(k_thr, n_samples, low_deg=20.0, high_deg=60.0,
                                               hold_min_samples=10, hold_max_samples=30)
            fuel = table(thr) + mj.prbs(k_fuel, n_samples, 3e-5, clock_samples=2)
            traj = mj.simulate(truth, thr, fuel, dt=DT, noise=NOISE, key=k_noise, plant=pl)
            if not bool(traj.ok):
                raise RuntimeError(f"fit study: the {plant} simulation failed")
            true = {n: float(getattr(truth, n)) for n in FIT_NAMES}
            t1 = time.perf_counter()
            res = fit_parameters(traj, list(FIT_NAMES), truth=true, window=20,
                                 max_steps=100)
            for i, n in enumerate(res.names):
                rows.append({"plant": plant, "trial": j, "name": n, "true": true[n],
                             "estimate": float(res.estimate[i]),
                             "std": float(res.std_error[i]),
                             "nominal": float(getattr(nominal, n)),
                             "success": bool(res.success),
                             "seconds": time.perf_counter() - t1})
        log(f"  fit on {plant}: {n_trials} records ({time.perf_counter() - t:.1f} s)")
    summary = {}
    for plant in plants:
        for n in FIT_NAMES:
            rs = [r for r in rows if (r["plant"], r["name"]) == (plant, n)]
            est = np.array([r["estimate"] for r in rs])
            std = np.array([r["std"] for r in rs])
            true = np.array([r["true"] for r in rs])
            rel = 100 * (est / true - 1)
            k = int(np.sum(np.abs(est - true) <= Z95 * std))
            summary.setdefault(plant, {})[n] = {
                "n": len(rs), "mean_abs_rel_error_pct": float(np.mean(np.abs(rel))),
                "worst_abs_rel_error_pct": float(np.max(np.abs(rel))),
                "bias_pct": float(np.mean(rel)),
                "median_rel_std_pct": float(np.median(100 * std / np.abs(true))),
                "coverage_95": k / len(rs), "coverage_95_ci": coverage_interval(k, len(rs))}
    return {"rows": rows, "summary": summary,
            "config": {"names": list(FIT_NAMES), "n_trials": n_trials,
                       "n_samples": n_samples, "noise": NOISE, "loss": "multiple_shooting",
                       "window": 20, "start": "nominal values", "plants": list(plants),
                       "fitted_names_only_dispersion": FIT_DISPERSION}}


def fit_table(summary: dict) -> str:
    lines = [f"{'plant':<34}{'name':<8}{'n':>4}{'mean|e|%':>10}{'worst%':>9}{'bias%':>8}"
             f"{'se%':>7}{'cover':>7}"]
    for plant, by in summary.items():
        label = plant + (" (exact model)" if plant == "fitted_names_only" else "")
        for n, v in by.items():
            lines.append(f"{label:<34}{n:<8}{v['n']:>4}{v['mean_abs_rel_error_pct']:>10.2f}"
                         f"{v['worst_abs_rel_error_pct']:>9.2f}{v['bias_pct']:>8.2f}"
                         f"{v['median_rel_std_pct']:>7.2f}{v['coverage_95']:>7.2f}")
    return "\n".join(lines)


def chain_table(summary: dict) -> str:
    lines = [f"{'plant':<28}{'n':>4}{'right':>7}{'wrong':>7}{'none':>6}{'delay':>7}"
             f"{'|onset err|':>12}{'mean|e|%':>10}{'bias%':>8}{'cover':>7}{'false/rec':>10}"]
    for plant, v in summary.items():
        e = v.get("estimation_given_right", {})
        oe = v.get("onset_error_samples", {})
        fa = v.get("false_alarms") or {}
        label = plant + (" (exact replay)" if plant == CONTROL else "")
        delay = v["median_detection_delay_samples"]
        per_rec = fa.get("per_record")
        lines.append(f"{label:<28}{v['n']:>4}{v['right_decision']:>7.2f}"
                     f"{v['wrong_decision']:>7.2f}{v['undecided_or_missed']:>6.2f}"
                     f"{np.nan if delay is None else delay:>7.1f}"
                     f"{oe.get('median_abs', np.nan):>12.1f}"
                     f"{e.get('mean_abs_rel_error_pct', np.nan):>10.2f}"
                     f"{e.get('bias_pct', np.nan):>8.2f}{e.get('coverage_95', np.nan):>7.2f}"
                     f"{np.nan if per_rec is None else per_rec:>10.2f}")
    return "\n".join(lines)
