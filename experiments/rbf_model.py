"""The paper's RBF engine model (section 4: Figs. 9/10, 14-17 and Table 5), the lag
readings, the number of hidden units, and what gradient training through the free run
adds on top of RLS.

Protocol. All data are closed-loop MVEM runs as the paper's training data: RAS throttle in
[20, 60] deg plus a PRBS on the fuel, 2070 samples at 0.1 s. Four realisations (seeds):

- *train* (noise-free, as the paper's MVEM data; a second copy with 0.2 % sensor noise,
  the reproduce pipeline's level, for the "noisy training" rows);
- *validation* (noise-free): picks the width factor from a grid and the gradient step to
  keep (early stopping); nothing is tuned on the test seed;
- *test* (noise-free, held out): every number of Table 5. The free-run (independent)
  model gets the inputs and the first `max_lag` measured outputs only; errors are scaled
  by the training data's min/max (eq. 14; docs/scoring.md "Model quality"). One-step
  (dependent) figures and RMSE beside it, labelled;
- *test + fault*: the same test run with a speed-sensor fault of +10 % (Table 3) in
  samples 250-299 (the Table 4 speed window), for Figs. 9/10;
- optional extra test seeds: spread across realisations and a count of free runs that
  diverge (the linear tail can make the free run unstable).

Variants per lag reading (`paper_text`: u(k-1), y(k-1), y(k-2), 10 regressors;
`paper_16`: 16 regressors; see `fdi._models._regressors`), all with 15 hidden units, K-means
centres and one shared p-nearest width:

- `rls_paper`: RLS as published, mu = 0.98, width factor 1;
- `rls_mu1`: mu = 1 (plain least squares), width factor 1;
- `rls_tuned`: mu = 1, width factor picked on validation;
- `rls_tuned_linear`: the same with a linear tail y = W phi + A x + b (not in the paper);
- `grad`, `grad_linear`: the library's Levenberg–Marquardt fit on the free-run residuals
  (`fdi.fit_free_run`; what the main pipeline trains, recorded there as
  "gradient_free_run"): one free run over the training record per iteration,
  `lm_iterations` iterations, the Charbonnier loss (`lm_l1_scale`, ~ the MAE scored
  here), one width per unit, every network array trained (centres, widths, W, b and A),
  started from the `rls_tuned(_linear)` solution; the iterate with the lowest
  validation free-run score is kept (the start included);
- `adam`, `adam_linear`: Optax Adam (warm-up + cosine schedule, global-norm clipping) on
  the truncated-window simulation loss (`fdi.simulation_loss`, windows of 50 samples
  started from the measured outputs), from the same RLS start, every network array
  trained, the step kept by validation free-run MAE (`grad_steps` steps: 1000, 200 in
  quick mode, where it gains little on its start);
- `grad_ms`: the library's `fdi.train_narx_grad` with multiple shooting (no early stop).

One more row outside the two readings (`metric_row`), the most accurate of the Adam rows at
15 units (full run, seed 0: scaled free-run MAE speed 0.0021, pressure 0.0032, temperature
0.0032, AFR 0.0062; three of the four Table 5 numbers beaten, temperature not: the paper's
is 0.0027; in quick mode the LM-fitted `paper_text/grad_linear` row is below its quick
numbers on all four outputs): `i12_o12/grad_metric_linear`, lags u(k-1), u(k-2), y(k-1),
y(k-2) (12 regressors; input lag 2 lets the net see a throttle step, which the manifold
temperature answers with a spike), a linear tail and a trainable (d, d) distance metric
P, phi_i = exp(-|P (x - c_i)|^2 / sigma^2) (`RBFNetwork.metric`, P = I at the start;
not in the paper), trained as the `adam*` rows from its RLS start
(`i12_o12/rls_tuned_linear`) but longer (`metric_steps` at `metric_lr`) with the
temperature error weighted x2 in the loss (`metric_weights`).

Modules: `_rbf_config` (constants, `Config`), `_rbf_data` (the closed-loop data sets),
`_rbf_scores` (errors, selection score, fault response), `_rbf_train` (RLS with a tuned
width, the LM free-run fit, gradient trainers), `_rbf_rows` (the Table 5 rows),
`_rbf_sweep` (hidden units), `_rbf_timing` (RLS cost), `_rbf_figures`; this module runs
them and writes the files.

Run: `python -m experiments.rbf_model [--quick] [--out DIR]`.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from experiments._rbf_config import DIVERGED as DIVERGED
from experiments._rbf_config import OUTPUTS as OUTPUTS
from experiments._rbf_config import SPECS as SPECS
from experiments._rbf_config import UNITS as UNITS
from experiments._rbf_config import Config as Config
from fdi import PAPER_TABLE5 as PAPER_TABLE5


def main(*, quick: bool = False, seed: int = 0, out_dir="results/rbf_model",
         config: Config | None = None, verbose: bool = True) -> dict:
    """Fit every variant, write the figures, `rbf_model.json` and `rbf_model.npz`.

    **Arguments:**

    - `quick`: a smoke-test configuration (fewer widths, sweep points, steps; < ~1 min).
    - `seed`: the base seed; the data seeds are the study's own in `fdi.seed_roles(seed,
      "rbf_model")` (`experiments._rbf_data.data_seeds`).
    - `out_dir`: output folder (created if missing).
    - `config`: overrides `Config()` / `Config.quick()`.

    **Returns:** the summary dict written to `rbf_model.json`.
    """
    import jax

    # x64 before mvem_jax is imported: its module-level constants take the dtype in force.
    jax.config.update("jax_enable_x64", True)
    import matplotlib

    matplotlib.use("Agg")

    import fdi
    import mvem_jax as mj
    from experiments._rbf_data import data_seeds, make_data
    from experiments._rbf_figures import fig_fault, fig_hidden, fig_outputs
    from experiments._rbf_rows import Table, figure_models, lag_reading_rows, metric_rows
    from experiments._rbf_scores import fault_response
    from experiments._rbf_sweep import hidden_sweep
    from experiments._rbf_timing import rls_timing

    cfg = config or (Config.quick() if quick else Config())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    timings = {}

    # ---- data: one compiled batch
    t = time.perf_counter()
    seeds = data_seeds(seed, cfg.extra_test_seeds)
    data, extra = make_data(cfg, seed)
    timings["data_s"] = time.perf_counter() - t
    say(f"data: {len(data)} closed-loop runs x {cfg.n_samples} samples "
        f"({timings['data_s']:.1f} s)")

    key = jax.random.key(seeds["key"])
    table = Table(data, extra, cfg, PAPER_TABLE5, say)
    rows, rows_by, models, grad_info = table.rows, table.rows_by, table.models, table.grad_info

    # ---- Table 5 variants, both lag readings, and the generalised-RBF row
    t = time.perf_counter()
    say(f"Table 5 (free-run MAE, scaled, held-out seed {seeds['test']}); paper: "
        + " ".join(f"{o} {v}" for o, v in PAPER_TABLE5.items()))
    lag_reading_rows(table, key)
    if cfg.metric_row:
        metric_rows(table, key)
    timings["table5_s"] = time.perf_counter() - t

    # ---- the model the figures show: best validation score among the noise-free
    # paper_text variants at 15 units
    spec0 = cfg.specs[0]
    main_name, best_rls = figure_models(table)

    # ---- MAE against hidden units (our RLS, with and without the tail, and gradients)
    t = time.perf_counter()
    sweep, labels = hidden_sweep(table, key)
    timings["hidden_sweep_s"] = time.perf_counter() - t

    # ---- Figs. 9/10: the fault
    fault_resp = {}
    series = {}
    for name in dict.fromkeys([main_name, best_rls, f"{spec0}/rls_tuned",
                               f"{spec0}/rls_tuned_linear"]):
        fault_resp[name], series[name] = fault_response(models[name], data, cfg)
    fr = fault_resp[main_name]
    a, b = cfg.fault_window
    say(f"speed-sensor fault +{cfg.fault_magnitude:.0%} in samples {a}-{b - 1}, model "
        f"{main_name}: dependent follows {fr['dependent']['follow_fraction']:.2f} of it, "
        f"independent {fr['independent']['follow_fraction']:.2f}")

    # ---- timings
    t = time.perf_counter()
    rls_t = rls_timing(data, cfg, key, full=not quick)
    timings["rls_timing_s"] = time.perf_counter() - t
    g_name = f"{spec0}/grad"
    grad_step = {"truncated": {k: grad_info[f"{spec0}/adam"][k] for k in
                               ("step_s", "compile_and_first_step_s", "window")},
                 "multiple_shooting": {k: grad_info[f"{spec0}/grad_ms"][k] for k in
                                       ("step_s", "compile_and_first_step_s", "window")},
                 "free_run_lm": {"wall_s_incl_compile":
                                 grad_info[g_name]["wall_s_incl_compile"],
                                 "iterations": sum(cfg.lm_iterations)},
                 "hidden": cfg.hidden, "samples": cfg.n_samples,
                 "note": "truncated: one jitted Adam step of fdi.simulation_loss (every window "
                         "of the 2070-sample record), steady state; multiple_shooting: "
                         "fdi.train_narx_grad wall time per step incl. its Python loop; "
                         "free_run_lm: one whole fdi.fit_free_run call (the grad row), "
                         "compilation included"}
    say(f"RLS {rls_t['hidden']} units x {rls_t['samples']} samples after compilation: "
        f"{rls_t['symmetric']['median_s'] * 1e3:.1f} ms (symmetric), "
        f"{rls_t['square_root']['median_s'] * 1e3:.1f} ms (square root); one gradient step "
        f"{grad_step['truncated']['step_s'] * 1e3:.2f} ms (truncated), "
        f"{grad_step['multiple_shooting']['step_s'] * 1e3:.2f} ms (multiple shooting)")

    # ---- figures and files
    t = time.perf_counter()
    tt = np.arange(cfg.n_samples) * cfg.dt
    u_test, y_test = data["test"]
    _, y_fault = data["test_fault"]
    files = {}
    for mode in ("dependent", "independent"):
        n = 9 if mode == "dependent" else 10
        files[f"fig{n}_{mode}_fault"] = fig_fault(
            out / f"fig{n}_{mode}_fault.png", tt, y_test[:, 0], y_fault[:, 0],
            series[main_name][mode], cfg.fault_window, mode, main_name)
    plot_models = {"RLS, paper setting (mu = 0.98, width x1)": f"{spec0}/rls_paper",
                   f"RLS, ours ({best_rls.split('/')[-1]})": best_rls,
                   f"figures' model ({main_name.split('/')[-1]})": main_name}
    preds = {label: np.asarray(fdi.predict_independent(models[n], u_test, y_test))
             for label, n in plot_models.items()}
    lo, hi = (np.asarray(models[main_name].y_scaler.lo), np.asarray(models[main_name].y_scaler.hi))
    files.update(fig_outputs(out, tt, y_test, preds, cfg.n_plot, lo, hi))
    files["mae_vs_hidden"] = fig_hidden(out / "mae_vs_hidden.png", sweep, PAPER_TABLE5)
    timings["figures_s"] = time.perf_counter() - t

    npz = {"time_s": tt, "u_test": u_test, "y_test": y_test, "y_test_fault": y_fault,
           "hidden_sweep": np.asarray(cfg.hidden_sweep)}
    for name, m in models.items():
        key_ = name.replace("/", "__")
        npz[f"free_run__{key_}"] = np.asarray(fdi.predict_independent(m, u_test, y_test))
    for name, s in series.items():
        for mode, p in s.items():
            npz[f"fault__{mode}__{name.replace('/', '__')}"] = p
    for label in labels:
        if label in sweep:
            npz[f"sweep__{label}"] = np.array([[np.nan if r[o] is None else r[o]
                                                for o in OUTPUTS] for r in sweep[label]])
    for name, info in grad_info.items():
        npz[f"loss_history__{name.replace('/', '__')}"] = info["history"]
    np.savez(out / "rbf_model.npz", **npz)
    files["npz"] = str(out / "rbf_model.npz")
    files["json"] = str(out / "rbf_model.json")

    g = rows_by[g_name]
    summary = {
        "version": mj.__version__, "seed": int(seed), "quick": bool(quick),
        "config": dataclasses.asdict(cfg),
        "protocol": "free-run (independent) model on noise-free held-out data of another "
                    f"seed ({seeds['test']}), outputs scaled by the training min/max (eq. 14); "
                    f"train seed {seeds['train']} (noise-free, or {cfg.noise:.1%} noise for "
                    f"the 'noisy' rows), validation seed {seeds['val']} picks widths and gradient "
                    "steps",
        "paper_table5": PAPER_TABLE5,
        "table5": rows,
        "main_model": main_name, "best_rls": best_rls,
        "gradient_vs_rls": {"grad": g_name, "rls": g["start"],
                            "improvement": g["improvement_vs_start"],
                            "all": {r["name"]: {"start": r["start"],
                                                "improvement": r["improvement_vs_start"]}
                                    for r in rows if "start" in r},
                            "note": "1 − MAE_trained / MAE_start on the held-out test seed; "
                                    "> 0 means the training improved; grad: "
                                    "Levenberg-Marquardt free-run fit (fdi.fit_free_run)"},
        "hidden_sweep": sweep,
        "fault": {"kind": "speed_sensor", "magnitude": cfg.fault_magnitude,
                  "window_samples": list(cfg.fault_window), "models": fault_resp},
        "timings": {"rls": rls_t, "grad_step": grad_step,
                    "stages_s": dict(timings, total=time.perf_counter() - t_start)},
        "files": files,
    }
    mj.write_json(out / "rbf_model.json", summary)
    for p in files.values():
        say(f"wrote {p}")
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--quick", action="store_true", help="smoke-test configuration")
    parser.add_argument("--out", default="results/rbf_model", help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    a = parser.parse_args()
    main(quick=a.quick, seed=a.seed, out_dir=a.out)
