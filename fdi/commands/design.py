"""Optimised detectors: the filter constant, the N-consecutive rule and the
per-output bands chosen on a validation sweep, against the fixed designs, on a held-out
sweep.

Protocol:
- The detector's model is the `mvem-fdi reproduce` one (15-unit independent RBF model,
  RLS, linear tail), trained on its data (`fdi.commands.reproduce.train`, seed `seed`).
- Sweeps: closed loop with the model-calibrated feed-forward table and the paper's PID,
  RAS throttle in [20, 60]°, sensor noise 0.2 %, `N_SAMPLES` samples at 0.1 s. Each
  faulty scenario carries one of the six faults, with its paper sign, at `FRACTIONS` of
  the paper's magnitude, from sample `ONSET` for `DURATION` samples; fault-free
  scenarios beside them. Validation and held-out sweeps differ only in their seeds.
- Scoring (docs/scoring.md): warm-up 50 and grace 50 samples as in reproduce; FAR per sample
  pooled over every scored fault-free sample of the sweep; delay per event from onset to
  the first alarm in the detection window; the *penalised* delay counts an undetected
  event as its whole window.
- Designs: *fixed* = reproduce's (μ 0.9, bands at the fault-free 0.999 quantile + 10 %,
  N = 3); *paper bands* = the paper's hand-chosen bands with μ 0.9, N = 1; *ROC search*
  over μ × N with bands scaled to the FAR budget; *gradient* per-channel widths and μ on
  the smooth surrogate of the delay (and, as a second row, of the per-sample TDR), started
  from the ROC winner; *CUSUM* (reset "zero") on the raw residuals. The
  FAR budget of the optimised designs is `SAFETY` times the fixed design's own FAR on the
  validation sweep: false alarms come in bursts where the model is worst, so a budget met
  exactly on validation scatters on held-out data; the factor buys "equal or lower FAR".
Writes `metrics.json`, `design.md`, `design.png` into `out_dir`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import fdi
import mvem_jax as mj

OUTPUTS = mj.OUTPUT_NAMES
N_SAMPLES = 600
ONSET = 250
DURATION = 150
FRACTIONS = (0.25, 0.5, 1.0)
SAFETY = 0.5
TARGET_SWEEP = (0.0, 0.0005, 0.001, 0.002, 0.005, 0.01)


def _sweep(P, ctrl, cfg, base_seed: int, per_cell: int, n_free: int, quick: bool):
    """(raw residual inputs) trajectories of one sweep: faults × fractions × seeds plus
    fault-free scenarios; returns (batch description rows, trajectories)."""
    rows, faults, seeds = [], [], []
    fractions = FRACTIONS[1:] if quick else FRACTIONS
    s = base_seed
    for name in mj.FAULT_NAMES:
        for frac in fractions:
            mag = frac * mj.PAPER_MAGNITUDES[name]
            for _ in range(per_cell):
                faults.append(mj.make_faults({name: (mag, (ONSET - 0.5) * cfg.dt,
                                                     (ONSET + DURATION - 0.5) * cfg.dt)}))
                rows.append({"fault": name, "fraction": frac, "magnitude": mag, "seed": s})
                seeds.append(s)
                s += 1
    for _ in range(n_free):
        faults.append(mj.no_faults())
        rows.append({"fault": "no_fault", "fraction": 0.0, "magnitude": 0.0, "seed": s})
        seeds.append(s)
        s += 1
    batch = fdi.make_batch(seeds, faults, 0.0, cfg.noise)
    trajs = fdi.run_scenarios(P, ctrl, batch, n_samples=N_SAMPLES, dt=cfg.dt)
    return rows, trajs


def train_config(quick: bool = False) -> fdi.TrainConfig:
    """The training configuration of the detector whose model the designs share."""
    return fdi.TrainConfig(classifier_hidden=(50,), extra_seeds=0, compare_paper_settings=False,
                           **({"kmeans_restarts": 2} if quick else {}))


def main(*, quick: bool = False, seed: int = 0, out_dir="results/detector_design",
         verbose: bool = True) -> dict:
    jax.config.update("jax_enable_x64", True)

    log = print if verbose else (lambda *a, **k: None)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    cfg = train_config(quick)
    tr = fdi.train_detector(cfg, seed)
    det = tr.detector
    log(f"detector trained ({time.perf_counter() - t_start:.1f} s)")

    per_cell, n_free = (1, 6) if quick else (3, 24)
    sets = {}
    for role, k in (("validation", 1), ("held_out", 2)):
        t0 = time.perf_counter()
        rows, trajs = _sweep(tr.params, tr.controller, cfg,
                             fdi.seed_roles(seed, "design")[role][0], per_cell * k,
                             n_free * k, quick)
        ok = np.asarray(trajs.ok)
        if not ok.all():
            raise RuntimeError(f"{role}: closed loop failed for scenarios "
                               f"{[rows[i] for i in np.flatnonzero(~ok)][:5]}")
        u = fdi.inputs_of(trajs)
        diag = jax.jit(jax.vmap(lambda u, y: fdi.diagnose(det, u, y)))(u, trajs.y_meas)
        sets[role] = (rows, fdi.design_set(diag.raw, trajs.label, dt=cfg.dt, warmup=cfg.warmup,
                                         grace=cfg.grace))
        log(f"{role} sweep: {len(rows)} scenarios x {N_SAMPLES} samples "
            f"({time.perf_counter() - t0:.1f} s)")
    val, test = sets["validation"][1], sets["held_out"][1]

    designs = {"fixed (reproduce)": fdi.BandDesign(det.mu, det.thresholds, det.n_consecutive),
               "paper bands": fdi.BandDesign(jnp.asarray(cfg.filter_mu), fdi.paper_thresholds(),
                                           1)}
    f_val = fdi.evaluate_design(designs["fixed (reproduce)"], val)
    target = SAFETY * f_val["far"]
    timings = {}
    t0 = time.perf_counter()
    roc = fdi.design_roc(val, target)
    timings["roc_search_s"] = time.perf_counter() - t0
    designs["ROC search"] = roc.design
    t0 = time.perf_counter()
    grad = fdi.design_gradient(val, target, init=roc.design, steps=60 if quick else 300)
    timings["gradient_s"] = time.perf_counter() - t0
    designs["gradient"] = grad.design
    grad_tdr = fdi.design_gradient(val, target, init=roc.design, steps=60 if quick else 300,
                                 objective="tdr")
    designs["gradient (TDR objective)"] = grad_tdr.design
    t0 = time.perf_counter()
    cus = fdi.design_cusum(val, target)
    timings["cusum_s"] = time.perf_counter() - t0
    designs["CUSUM"] = cus.design
    log(f"designs: ROC {timings['roc_search_s']:.1f} s, gradient {timings['gradient_s']:.1f} "
        f"s, CUSUM {timings['cusum_s']:.1f} s; FAR budget {target:.5f} ({SAFETY} x the "
        f"fixed design's validation FAR {f_val['far']:.5f})")

    results = {}
    for name, d in designs.items():
        results[name] = {"validation": fdi.evaluate_design(d, val),
                         "held_out": fdi.evaluate_design(d, test),
                         "parameters": _describe(d)}
    # the trade-off curve of the ROC search on held-out data, one point per budget
    curve = []
    for tgt in TARGET_SWEEP:
        d = fdi.design_roc(val, tgt).design
        ho = fdi.evaluate_design(d, test)
        curve.append({"target_far": tgt, "mu": float(d.mu), "n_consecutive": d.n_consecutive,
                      "held_out_far": ho["far"], "held_out_penalised_delay_s":
                      ho["penalised_delay_s"], "held_out_mean_delay_s": ho["mean_delay_s"],
                      "held_out_detected": ho["detected"]})
    fixed_ho = results["fixed (reproduce)"]["held_out"]
    verdict = {}
    for name in ("ROC search", "gradient", "gradient (TDR objective)", "CUSUM"):
        ho = results[name]["held_out"]
        verdict[name] = {
            "lower_mean_delay": ho["mean_delay_s"] < fixed_ho["mean_delay_s"],
            "lower_penalised_delay": ho["penalised_delay_s"] < fixed_ho["penalised_delay_s"],
            "far_equal_or_lower": ho["far"] <= fixed_ho["far"],
            "detected_equal_or_more": ho["detected"] >= fixed_ho["detected"]}
    metrics = {
        "protocol": {"n_samples": N_SAMPLES, "onset": ONSET, "duration": DURATION,
                     "fractions_of_paper_magnitude": list(FRACTIONS[1:] if quick
                                                          else FRACTIONS),
                     "noise": cfg.noise, "dt": cfg.dt, "warmup": cfg.warmup,
                     "grace": cfg.grace, "validation_scenarios": len(sets["validation"][0]),
                     "held_out_scenarios": len(sets["held_out"][0]), "seed": seed,
                     "far_budget": target, "safety": SAFETY,
                     "fixed_validation_far": f_val["far"], "quick": quick},
        "designs": results, "verdict_vs_fixed_on_held_out": verdict,
        "roc_grid_validation": roc.grid, "cusum_grid_validation": cus.grid,
        "gradient_trace": grad.grid, "gradient_tdr_trace": grad_tdr.grid,
        "roc_tradeoff_held_out": curve,
        "timings_s": {**timings, "total": time.perf_counter() - t_start},
    }
    _write(out / "metrics.json", json.dumps(_clean(metrics), indent=2))
    _write(out / "design.md", _markdown(metrics))
    _figure(out / "design.png", results, curve)
    log(_markdown(metrics))
    log(f"wrote {out / 'design.md'}, {out / 'design.png'}, {out / 'metrics.json'} "
        f"({metrics['timings_s']['total']:.1f} s)")
    return metrics


def _describe(d) -> dict:
    if isinstance(d, fdi.BandDesign):
        return {"kind": "bands", "mu": float(d.mu), "n_consecutive": d.n_consecutive,
                "lower": np.asarray(d.thresholds.lower).tolist(),
                "upper": np.asarray(d.thresholds.upper).tolist()}
    return {"kind": "cusum", "bias": np.asarray(d.bias).tolist(),
            "drift": np.asarray(d.drift).tolist(), "threshold": np.asarray(d.threshold).tolist()}


def _clean(x):
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def _write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _fmt(v, f="{:.3f}"):
    return "—" if v is None else f.format(v)


def _markdown(m) -> str:
    p = m["protocol"]
    lines = [
        "## Optimised detectors (held-out sweep)",
        "",
        f"Validation {p['validation_scenarios']} and held-out {p['held_out_scenarios']} "
        f"scenarios of {p['n_samples']} samples (dt {p['dt']} s; one fault from sample "
        f"{p['onset']} for {p['duration']} samples at {p['fractions_of_paper_magnitude']} of "
        f"the paper's magnitude, or none; noise {p['noise']}); warm-up {p['warmup']}, grace "
        f"{p['grace']}. FAR budget of the optimised designs = {p['safety']} × the fixed design's "
        f"validation FAR ({p['fixed_validation_far']:.5f}) = {p['far_budget']:.5f}.",
        "",
        "| design | μ | N | FAR | detected | mean delay (s) | p90 delay (s) | "
        "penalised delay (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in m["designs"].items():
        ho, par = r["held_out"], r["parameters"]
        mu = _fmt(par.get("mu"), "{:.3f}") if par["kind"] == "bands" else "—"
        n = str(par.get("n_consecutive", "—"))
        lines.append(f"| {name} | {mu} | {n} | {_fmt(ho['far'], '{:.5f}')} | "
                     f"{_fmt(ho['detected'])} | {_fmt(ho['mean_delay_s'])} | "
                     f"{_fmt(ho['p90_delay_s'])} | {_fmt(ho['penalised_delay_s'])} |")
    lines += ["", "Mean delay per fault (s, detected events; held-out):", "",
              "| design | " + " | ".join(mj.FAULT_NAMES) + " |",
              "|---|" + "---|" * len(mj.FAULT_NAMES)]
    for name, r in m["designs"].items():
        pc = r["held_out"]["per_class"]
        cells = []
        for i in range(1, len(mj.FAULT_NAMES) + 1):
            c = pc.get(i) or pc.get(str(i))
            cells.append("—" if c is None else f"{_fmt(c['mean_delay_s'], '{:.2f}')} "
                         f"({c['detected']:.2f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "(detected fraction in brackets)", "", "Verdict against the fixed design "
              "(held-out): " + "; ".join(
                  f"{k}: mean delay {'lower' if v['lower_mean_delay'] else 'NOT lower'}, FAR "
                  f"{'equal or lower' if v['far_equal_or_lower'] else 'HIGHER'}"
                  for k, v in m["verdict_vs_fixed_on_held_out"].items()), ""]
    return "\n".join(lines)


def _figure(path: Path, results: dict, curve: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 4.2))
    names = list(results)
    w = 0.8 / len(names)
    x = np.arange(len(mj.FAULT_NAMES))
    for j, name in enumerate(names):
        pc = results[name]["held_out"]["per_class"]
        vals = [(pc.get(i) or {}).get("mean_delay_s") for i in range(1, len(x) + 1)]
        a1.bar(x + (j - len(names) / 2 + 0.5) * w,
               [np.nan if v is None else v for v in vals], w, label=name, color=f"C{j}")
    a1.set_xticks(x, [n.replace("_", "\n") for n in mj.FAULT_NAMES], fontsize=8)
    a1.set_ylabel("mean detection delay, s (held-out)")
    a1.legend(fontsize=7)
    a1.set_title("Detection delay per fault")
    fa = [c["held_out_far"] for c in curve]
    pd = [c["held_out_penalised_delay_s"] for c in curve]
    a2.plot(fa, pd, "k.--", lw=0.8, label="ROC search at budgets " + ", ".join(
        f"{c['target_far']:g}" for c in curve))
    for j, (name, r) in enumerate(results.items()):
        ho = r["held_out"]
        a2.plot(ho["far"], ho["penalised_delay_s"], "s", ms=7, color=f"C{j}", label=name)
    a2.set_xscale("symlog", linthresh=1e-4)
    a2.set_yscale("log")
    a2.set_xlabel("FAR (held-out, per sample; linear below 1e-4)")
    a2.set_ylabel("penalised mean delay, s")
    a2.set_title("Delay vs false-alarm rate")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_parser(subparsers):
    """Register `mvem-fdi design` on an argparse subparsers object."""
    p = subparsers.add_parser("design", help="optimised detectors: filter constant, "
                              "N-consecutive rule and bands by ROC search and by gradient, "
                              "and CUSUM, against the fixed design on a held-out sweep")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--quick", action="store_true", help="smaller sweeps, fewer steps")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_design)
    return p


def cmd_design(args) -> int:
    main(quick=args.quick, seed=args.seed, out_dir=args.out)
    return 0
