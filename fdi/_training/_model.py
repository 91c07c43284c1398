"""The independent (free-run) RBF model of the detector: RLS fits of every candidate on the
training seed's noise-free outputs, the choice on the validation seed, Table 5 on the test
seed."""

from __future__ import annotations

import jax
import numpy as np

import mvem_jax as mj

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


def fit_model(cfg: TrainConfig, U, Y, Yc, role: dict, base: int):
    """`(model, model_info)`: the candidate with the lowest mean validation MAE."""
    i_tr, i_val, i_te = role["train"], role["val"], role["test_model"]
    key = jax.random.key(base + 7)

    def fit(spec="paper_text", ws=5.0, mu=cfg.rls_mu, linear=cfg.linear):
        # noise-free training data (y_true), as the paper's MVEM data
        return fit_narx_rls(U[i_tr], Yc[i_tr], cfg.hidden, model_spec(spec), key=key, mu=mu,
                            width_scale=ws, n_init=cfg.kmeans_restarts, linear=linear)

    def mae(m, i, y=Yc, dependent=False):
        return free_run_mae(m, U[i], y[i], dependent=dependent)

    cands = {}
    for spec, ws in cfg.model_candidates:
        m = fit(spec, ws)
        cands[(spec, ws)] = (m, mae(m, i_val))
    (spec_c, ws_c), (model, _) = min(cands.items(), key=lambda kv: _score(kv[1][1]))
    model_info = {"method": "rls", "hidden": cfg.hidden, "spec": spec_c, "rls_mu": cfg.rls_mu,
                  "linear_tail": cfg.linear, "width_scale": ws_c,
                  "training_data": "noise-free (y_true of the training seed), as the paper's "
                                   "MVEM data",
                  "selection_seeds": [base + 2], "test_seed": base + 3,
                  "candidates": [{"spec": sp, "width_scale": w,
                                  "mae_scaled_validation": v[1]}
                                 for (sp, w), v in cands.items()],
                  "mae_scaled": mae(model, i_te),
                  "mae_scaled_noisy_test": mae(model, i_te, Y),
                  "mae_scaled_dependent": mae(model, i_te, dependent=True),
                  "protocol": "free-run (independent) model on noise-free data of the test "
                              "seed, which no selection step used; outputs scaled by the "
                              "training min/max (eq. 14); the lags and width factor were "
                              "chosen on the validation seed"}
    variants = {}
    if cfg.compare_paper_settings:
        variants["pure RBF (no linear tail)"] = mae(fit(spec_c, ws_c, linear=False), i_te)
        variants["paper design (pure RBF, mu=0.98, width x1)"] = mae(
            fit_narx_rls(U[i_tr], Yc[i_tr], cfg.hidden, "paper_text", key=key, mu=0.98,
                         n_init=cfg.kmeans_restarts), i_te)
        variants["16 inputs (paper_16)"] = mae(fit("paper_16", ws_c), i_te)
    model_info["variants"] = variants
    model_info["why_not_gradient_model"] = (
        "the most accurate 15-unit model (experiments.rbf_model, i12_o12/grad_metric_linear: "
        "40 000 Adam steps through the free run) does not fit the time budget of this "
        "command; its RLS start (i12_o12, linear tail) is among the candidates above")
    return model, model_info
