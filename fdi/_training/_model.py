"""The independent (free-run) RBF model of the detector: RLS fits of every candidate on the
training seed's noise-free outputs, the choice on the validation seed, then
Levenberg–Marquardt through the free run (`fdi.fit_free_run`) from one candidate, kept if
the validation seed prefers it; Table 5 as the mean and the worst over the test seeds."""

from __future__ import annotations

import numpy as np

import mvem_jax as mj

from .._models._fit_free_run import fit_free_run
from .._models._narx import fit_narx_rls, predict_dependent, predict_independent
from ._config import TrainConfig
from ._plans import model_spec


def free_run_mae(model, u, y, *, dependent: bool = False) -> dict:
    """Per-output mean absolute error of the model's free run (or one-step prediction),
    outputs scaled by the training min/max (paper eq. 14), after the model's lags. A run
    that left the data's range has diverged: its value is `None`, not a huge number."""
    pred = predict_dependent(model, u, y) if dependent else predict_independent(model, u, y)
    lo, hi = np.asarray(model.y_scaler.lo), np.asarray(model.y_scaler.hi)
    err = np.abs(np.asarray(pred - y))[model.max_lag:] / (hi - lo)
    return {o: (float(v) if np.isfinite(v) and v < 1.0 else None)
            for o, v in zip(mj.OUTPUT_NAMES, err.mean(0))}


def _score(d):
    return float(np.mean(list(d.values()))) if None not in d.values() else np.inf


def _over_seeds(per_seed: list[dict]) -> tuple[dict, dict]:
    """(mean, worst) per output over the test seeds; None where any seed diverged."""
    mean, worst = {}, {}
    for o in mj.OUTPUT_NAMES:
        v = [d[o] for d in per_seed]
        mean[o] = None if None in v else float(np.mean(v))
        worst[o] = None if None in v else float(np.max(v))
    return mean, worst


def fit_model(cfg: TrainConfig, U, Y, Yc, role: dict, seeds: dict, key):
    """`(model, model_info)`: the RLS candidate with the lowest mean validation MAE, or
    (with `cfg.model_training == "gradient_free_run"`) the LM fit from `cfg.free_run_start`
    if its validation MAE is lower still. `seeds` maps run names to their seeds; `key`
    seeds K-means."""
    i_tr, i_val = role["train"], role["val"]
    tests = ["test_model"] + [f"test_model:{j}" for j in range(1, cfg.n_model_test)]
    i_te = [role[t] for t in tests]

    def fit(spec="paper_text", ws=5.0, mu=cfg.rls_mu, linear=cfg.linear):
        # noise-free training data (y_true), as the paper's MVEM data
        return fit_narx_rls(U[i_tr], Yc[i_tr], cfg.hidden, model_spec(spec), key=key, mu=mu,
                            width_scale=ws, n_init=cfg.kmeans_restarts, linear=linear)

    def table5(m, y=Yc, dependent=False):
        per_seed = [free_run_mae(m, U[i], y[i], dependent=dependent) for i in i_te]
        return (*_over_seeds(per_seed), per_seed)

    cands = {}
    for spec, ws in cfg.model_candidates:
        m = fit(spec, ws)
        cands[(spec, ws)] = (m, free_run_mae(m, U[i_val], Yc[i_val]))
    (spec_c, ws_c), (rls_model, rls_val) = min(cands.items(), key=lambda kv: _score(kv[1][1]))
    rls_mean, rls_worst, rls_seeds = table5(rls_model)
    info = {"hidden": cfg.hidden, "rls_mu": cfg.rls_mu, "linear_tail": cfg.linear,
            "training_data": "noise-free (y_true of the training seed), as the paper's "
                             "MVEM data",
            "training_seed": seeds["train"], "selection_seeds": [seeds["val"]],
            "test_seeds": [seeds[t] for t in tests],
            "candidates": [{"spec": sp, "width_scale": w, "mae_scaled_validation": v[1]}
                           for (sp, w), v in cands.items()],
            "rls": {"spec": spec_c, "width_scale": ws_c, "mae_scaled_validation": rls_val,
                    "mae_scaled": rls_mean, "mae_scaled_worst": rls_worst,
                    "mae_scaled_per_seed": rls_seeds}}
    model, training = rls_model, "rls"
    if cfg.model_training == "gradient_free_run":
        spec_s, ws_s = cfg.free_run_start
        start = cands[(spec_s, ws_s)][0] if (spec_s, ws_s) in cands else fit(spec_s, ws_s)
        lm, rec = fit_free_run(
            start, U[i_tr], Yc[i_tr], validation=(U[i_val], Yc[i_val]),
            horizons=cfg.free_run_horizons, iterations=cfg.free_run_iterations,
            l1_scale=cfg.free_run_l1_scale, output_weights=cfg.free_run_output_weights)
        lm_val = free_run_mae(lm, U[i_val], Yc[i_val])
        info["gradient_free_run"] = {
            "start": {"spec": spec_s, "width_scale": ws_s},
            "method": "Levenberg-Marquardt on the free-run residuals (fdi.fit_free_run)",
            "horizons": list(cfg.free_run_horizons),
            "iterations": list(cfg.free_run_iterations),
            "l1_scale": cfg.free_run_l1_scale,
            "output_weights": (None if cfg.free_run_output_weights is None
                               else list(cfg.free_run_output_weights)),
            "best_iteration": int(rec.best_iteration),
            "mae_scaled_validation": lm_val,
            "training_loss_first_last": [float(rec.loss[0]), float(rec.loss[-1])]}
        if _score(lm_val) <= _score(rls_val):  # the validation seed decides
            model, training, spec_c, ws_c = lm, "gradient_free_run", spec_s, ws_s
    mean, worst, per_seed = table5(model)
    info.update({
        "method": training, "training": training, "spec": spec_c, "width_scale": ws_c,
        "mae_scaled": mean, "mae_scaled_worst": worst, "mae_scaled_per_seed": per_seed,
        "mae_scaled_noisy_test": table5(model, Y)[0],
        "mae_scaled_dependent": table5(model, dependent=True)[0],
        "protocol": f"free-run (independent) model on noise-free data of {len(i_te)} test "
                    "seeds, which no selection step or study used (mean and worst over "
                    "them); outputs scaled by the training min/max (eq. 14); the lags, width "
                    "factor and gradient stopping point were chosen on the validation seed"})
    variants = {}
    if cfg.compare_paper_settings:
        variants["pure RBF (no linear tail)"] = table5(fit(spec_c, ws_c, linear=False))[0]
        variants["paper design (pure RBF, mu=0.98, width x1)"] = table5(
            fit_narx_rls(U[i_tr], Yc[i_tr], cfg.hidden, "paper_text", key=key, mu=0.98,
                         n_init=cfg.kmeans_restarts))[0]
        variants["16 inputs (paper_16)"] = table5(fit("paper_16", ws_c))[0]
    info["variants"] = variants
    return model, info
