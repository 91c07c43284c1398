"""Diagnosis without being told: the detector's alarm and the classifier's decision feed
the estimator; and parameter fitting (`mvem_jax.fit_parameters`) on mismatched plants.

**The chain** (`run_chain`): a Table 4 record of a plant (`_diagnosis_mismatch.PLANTS`,
magnitudes paper·U(0.5, 1.5)) goes through `fdi.diagnose` with a detector trained on
the nominal engine (`fdi.train_detector`, quick configuration). For each true
fault, `locate` takes the first alarm at or after its onset (within `SEARCH` samples)
as the detected onset k_a and the most frequent non-zero decision over the next
`WINDOW` samples as the decided fault. The estimator then gets only these: the decided
name, the window [k_a, k_a + `WINDOW`) and `estimate_onset=True` over `LEAD` samples
either side of k_a (the record's fault duration is not used). Reported: how often the
decision is right, the detection delay and the estimated onset's error (samples), the
estimation error and coverage given a right decision, and what the estimator says when
the decision is wrong (its σ̂ against the right decisions').

**Fitting** (`run_fit`): an open-loop record (RAS throttle, nominal feed-forward + a
fuel PRBS, noise 0.2 %) of a plant, `FIT_NAMES` fitted from their nominal values by
multiple shooting; the other parameters stay nominal in the model. Plants:
`member_fitted_only` (a fleet member dispersed in `FIT_NAMES` only: the model can match
it exactly, the exact-replay reference), `fleet` (a member dispersed in every
`FLEET_DISPERSION` field: V_i, s_i and friction differ but are not fitted) and
`adiabatic` (nominal parameters, adiabatic manifold; the truth is the nominal value).
Reported per name: the error against the plant's true value and the coverage of
estimate ± 1.96·std_error.
"""

from __future__ import annotations

import numpy as np

from ._diagnosis_mismatch import (
    DT,
    FLEET_DISPERSION,
    NOISE,
    PLANTS,
    Z95,
    coverage_interval,
    draw_magnitudes,
    make_record,
    member,
    summarise,
)

SEARCH = 60  # samples after a true onset in which its alarm is looked for
WINDOW = 30  # samples from the alarm given to the estimator
LEAD = 15  # onset candidates either side of the alarm
FIT_NAMES = ("I_ac", "k_b", "m_at1", "tau_f")
FIT_PLANTS = ("member_fitted_only", "fleet", "adiabatic")


def locate(alarm, decision, k_lo: int, k_hi: int, window: int = WINDOW):
    """(first alarm sample in [k_lo, k_hi), decided class) or (None, 0) if no alarm; the
    class is the most frequent non-zero decision over [k_a, k_a + window) (0 if none;
    ties to the lower class)."""
    a = np.asarray(alarm, bool)
    d = np.asarray(decision, int)
    if a.shape != d.shape or a.ndim != 1:
        raise ValueError(f"alarm and decision must be (N,) arrays; got {a.shape}, {d.shape}")
    if not 0 <= k_lo < k_hi:
        raise ValueError(f"need 0 <= k_lo < k_hi, got {k_lo}, {k_hi}")
    hits = np.flatnonzero(a[k_lo:k_hi])
    if hits.size == 0:
        return None, 0
    k_a = k_lo + int(hits[0])
    seg = d[k_a:k_a + window]
    seg = seg[seg > 0]
    if seg.size == 0:
        return k_a, 0
    return k_a, int(np.argmax(np.bincount(seg)))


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


def run_chain(detector, *, plants, n_trials: int, seed: int = 0, log=print) -> dict:
    """The name- and window-free chain on `n_trials` Table 4 records per plant."""
    import time

    import jax
    import jax.numpy as jnp

    import fdi
    import mvem_jax as mj
    from fdi._diagnosis._estimate import estimate_fault

    P = mj.EngineParams()
    ctrl = mj.default_controller(P)
    diag = jax.jit(fdi.diagnose)
    rows = []
    for plant in plants:
        t = time.perf_counter()
        ip = PLANTS.index(plant)
        base = jax.random.key(800_000 + 10_000 * int(seed) + 1000 * ip)
        for j in range(n_trials):
            k = jax.random.fold_in(base, j)
            mags = draw_magnitudes(jax.random.fold_in(k, 1))
            rec = make_record(plant, jax.random.fold_in(k, 2), ctrl, mags)
            u = jnp.stack([rec["throttle"], jnp.asarray(rec["fuel"])], -1)
            d = diag(detector, u, jnp.asarray(rec["y_meas"]))
            alarm, decision = np.asarray(d.alarm), np.asarray(d.decision)
            for i, (name, k_on) in enumerate(fdi.TABLE4_ONSETS):
                k_a, cls = locate(alarm, decision, k_on, k_on + SEARCH)
                row = {"plant": plant, "trial": j, "fault": name, "true": mags[name],
                       "true_onset": k_on, "detected": k_a is not None,
                       "alarm_sample": k_a, "decided": mj.FAULT_NAMES[cls - 1] if cls else
                       None, "right": cls == i + 1}
                if cls:
                    est = estimate_fault(P, ctrl, rec["throttle"], rec["y_meas"],
                                         row["decided"], (k_a - 0.5) * DT,
                                         (k_a + WINDOW - 0.5) * DT, dt=DT,
                                         estimate_onset=True, lead=LEAD)
                    row.update(estimate=float(est.magnitude), std=float(est.magnitude_std),
                               sigma=float(est.sigma),
                               onset_error_samples=round(float(est.onset_s) / DT + 0.5)
                               - k_on)
                rows.append(row)
        log(f"  chain on {plant}: {n_trials} records ({time.perf_counter() - t:.1f} s)")
    return {"rows": rows, "summary": {p: chain_summary([r for r in rows if r["plant"] == p])
                                      for p in plants},
            "config": {"search_samples": SEARCH, "window_samples": WINDOW,
                       "onset_lead_samples": LEAD, "n_trials": n_trials,
                       "plants": list(plants)}}


def chain_summary(rows: list[dict]) -> dict:
    """Decision rate, delays and the estimates given right / wrong decisions."""
    n = len(rows)
    det = [r for r in rows if r["detected"]]
    right = [r for r in rows if r["right"]]
    wrong = [r for r in rows if r.get("decided") and not r["right"]]
    out = {"n": n, "detected": len(det) / n, "right_decision": len(right) / n,
           "wrong_decision": len(wrong) / n,
           "undecided_or_missed": (n - len(right) - len(wrong)) / n,
           "median_detection_delay_samples": (float(np.median(
               [r["alarm_sample"] - r["true_onset"] for r in det])) if det else None)}
    if right:
        oe = np.array([r["onset_error_samples"] for r in right])
        out["onset_error_samples"] = {"median_abs": float(np.median(np.abs(oe))),
                                      "max_abs": int(np.max(np.abs(oe))),
                                      "within_3": float(np.mean(np.abs(oe) <= 3))}
        out["estimation_given_right"] = summarise(right)
        out["median_sigma_right"] = float(np.median([r["sigma"] for r in right]))
    if wrong:
        out["median_sigma_wrong"] = float(np.median([r["sigma"] for r in wrong]))
        out["wrong_pairs"] = sorted({f"{r['fault']}->{r['decided']}" for r in wrong})
    return out


def run_fit(*, n_trials: int, n_samples: int, seed: int = 0, plants=FIT_PLANTS,
            log=print) -> dict:
    """`mvem_jax.fit_parameters` on open-loop records of mismatched plants."""
    import time

    import jax

    import mvem_jax as mj
    from mvem_jax._fit._api import fit_parameters

    nominal = mj.EngineParams()
    table = mj.calibrate_feedforward(nominal)
    rows = []
    for ip, plant in enumerate(plants):
        t = time.perf_counter()
        for j in range(n_trials):
            k = jax.random.fold_in(jax.random.key(700_000 + 10_000 * int(seed) + 1000 * ip), j)
            k_p, k_thr, k_fuel, k_noise = jax.random.split(k, 4)
            opts = mj.ModelOptions()
            if plant == "member_fitted_only":
                truth = member(mj.sample_fleet(k_p, 1, {n: FLEET_DISPERSION[n]
                                                     for n in FIT_NAMES}), 0)
            elif plant == "fleet":
                truth = member(mj.sample_fleet(k_p, 1, FLEET_DISPERSION), 0)
            elif plant == "adiabatic":
                truth, opts = nominal, mj.ModelOptions(pressure_form="adiabatic")
            else:
                raise ValueError(f"plant={plant!r} is not one of {FIT_PLANTS}")
            thr = mj.random_amplitude_sequence(k_thr, n_samples, low_deg=20.0, high_deg=60.0,
                                               hold_min_samples=10, hold_max_samples=30)
            fuel = table(thr) + mj.prbs(k_fuel, n_samples, 3e-5, clock_samples=2)
            traj = mj.simulate(truth, thr, fuel, dt=DT, options=opts, noise=NOISE,
                               key=k_noise)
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
                       "window": 20, "start": "nominal values", "plants": list(plants)}}


def fit_table(summary: dict) -> str:
    lines = [f"{'plant':<34}{'name':<8}{'n':>4}{'mean|e|%':>10}{'worst%':>9}{'bias%':>8}"
             f"{'se%':>7}{'cover':>7}"]
    for plant, by in summary.items():
        label = plant + (" (exact model)" if plant == "member_fitted_only" else "")
        for n, v in by.items():
            lines.append(f"{label:<34}{n:<8}{v['n']:>4}{v['mean_abs_rel_error_pct']:>10.2f}"
                         f"{v['worst_abs_rel_error_pct']:>9.2f}{v['bias_pct']:>8.2f}"
                         f"{v['median_rel_std_pct']:>7.2f}{v['coverage_95']:>7.2f}")
    return "\n".join(lines)


def chain_table(summary: dict) -> str:
    lines = [f"{'plant':<28}{'n':>4}{'right':>7}{'wrong':>7}{'none':>6}{'delay':>7}"
             f"{'|onset err|':>12}{'mean|e|%':>10}{'bias%':>8}{'cover':>7}"]
    for plant, v in summary.items():
        e = v.get("estimation_given_right", {})
        oe = v.get("onset_error_samples", {})
        label = plant + (" (exact replay)" if plant == "exact_replay" else "")
        lines.append(f"{label:<28}{v['n']:>4}{v['right_decision']:>7.2f}"
                     f"{v['wrong_decision']:>7.2f}{v['undecided_or_missed']:>6.2f}"
                     f"{v['median_detection_delay_samples'] or np.nan:>7.1f}"
                     f"{oe.get('median_abs', np.nan):>12.1f}"
                     f"{e.get('mean_abs_rel_error_pct', np.nan):>10.2f}"
                     f"{e.get('bias_pct', np.nan):>8.2f}{e.get('coverage_95', np.nan):>7.2f}")
    return "\n".join(lines)
