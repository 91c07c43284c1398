"""The RBF-model study's Table 5 rows (`experiments.rbf_model`): the `Table` that records
each model's scores, and the variants it holds, per lag reading (RLS as published, mu = 1,
tuned width, linear tail, Levenberg–Marquardt free-run fit, Adam on truncated windows,
multiple shooting, noisy training) and the generalised-RBF row (input lags 1-2, trainable
metric)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from experiments._rbf_config import OUTPUTS, Config
from experiments._rbf_scores import errors, named, score
from experiments._rbf_train import fit_tuned, grad_ms, grad_train, lm_train


@dataclasses.dataclass
class Table:
    """The rows of Table 5 as they are recorded, and the models behind them.

    - `data`: the data sets (`experiments._rbf_data.make_data`).
    - `extra`: names of the extra test sets in `data` (spread across realisations).
    - `cfg`: the study's `Config`.
    - `paper`: the paper's Table 5 (scaled free-run MAE per output), for `ratio_to_paper`.
    - `say`: where progress lines go (`print`, or nothing).
    - `rows`, `rows_by`, `models`: the rows in order, by name, and the model of each.
    - `grad_info`: training records of the gradient rows whose loss histories are kept.
    """

    data: dict
    extra: list
    cfg: Config
    paper: dict
    say: Callable
    rows: list = dataclasses.field(default_factory=list)
    rows_by: dict = dataclasses.field(default_factory=dict)
    models: dict = dataclasses.field(default_factory=dict)
    grad_info: dict = dataclasses.field(default_factory=dict)

    def extra_stats(self, model) -> dict:
        """Free-run MAE over the extra test seeds: mean, max, and how many diverged."""
        e = [errors(model, *self.data[r]) for r in self.extra]
        maes = np.array([x["mae"] for x in e])
        with np.errstate(all="ignore"):
            return {"n": len(e), "n_diverged": int(sum(x["diverged"] for x in e)),
                    "mae_mean": named(np.mean(maes, 0)), "mae_max": named(np.max(maes, 0))}

    def record(self, name, model, *, spec, method, mu, width_scale, linear, train="train",
               info=None, start=None) -> dict:
        """Score `model` on the test (free run and one step) and validation sets, add its
        row (relative to row `start`'s test MAE if given) and print one line."""
        data, cfg = self.data, self.cfg
        test = errors(model, *data["test"])
        row = {"name": name, "spec": spec, "method": method, "hidden": model.net.n_hidden,
               "mu": mu, "width_scale": width_scale, "linear_tail": linear,
               "training_noise": cfg.noise if train == "train_noisy" else 0.0,
               "mae_free_run": named(test["mae"]), "rmse_free_run": named(test["rmse"]),
               "diverged": test["diverged"],
               "mae_dependent": named(errors(model, *data["test"], dependent=True)["mae"]),
               "mae_free_run_validation": named(errors(model, *data["val"])["mae"]),
               "ratio_to_paper": named(test["mae"] / np.array(list(self.paper.values())))}
        if self.extra:
            row["extra_seeds"] = self.extra_stats(model)
        if start is not None:
            s = np.array([np.nan if (v := self.rows_by[start]["mae_free_run"][o]) is None
                          else v for o in OUTPUTS])
            g = test["mae"]
            row["start"] = start
            row["improvement_vs_start"] = {
                **named(1.0 - g / s), "mean_mae": float(1.0 - np.mean(g) / np.mean(s))}
        if info is not None:
            row["training"] = {k: v for k, v in info.items() if k != "history"}
        self.rows.append(row)
        self.rows_by[name] = row
        self.models[name] = model
        self.say(f"  {name:34s} " + " ".join(f"{o} {row['mae_free_run'][o] or np.inf:.4f}"
                                             for o in OUTPUTS))
        return row


def lag_reading_rows(table: Table, key) -> None:
    """The Table 5 variants of each lag reading in `cfg.specs`, at `cfg.hidden` units."""
    import fdi

    data, cfg, record = table.data, table.cfg, table.record
    for spec in cfg.specs:
        h = cfg.hidden
        m = fdi.fit_narx_rls(*data["train"], h, spec, key=key, mu=0.98, width_scale=1.0,
                             n_init=cfg.kmeans_restarts)
        record(f"{spec}/rls_paper", m, spec=spec, method="rls", mu=0.98, width_scale=1.0,
               linear=False)
        m = fdi.fit_narx_rls(*data["train"], h, spec, key=key, mu=1.0, width_scale=1.0,
                             n_init=cfg.kmeans_restarts)
        record(f"{spec}/rls_mu1", m, spec=spec, method="rls", mu=1.0, width_scale=1.0,
               linear=False)
        for linear in (False, True):
            suffix = "_linear" if linear else ""
            m, ws, scores = fit_tuned(data, h, spec, key, cfg, linear=linear)
            r = record(f"{spec}/rls_tuned{suffix}", m, spec=spec, method="rls", mu=1.0,
                       width_scale=ws, linear=linear)
            r["width_scores_validation"] = scores
            if spec in cfg.grad_specs:
                g, info = lm_train(m, data, cfg)
                table.grad_info[f"{spec}/grad{suffix}"] = info
                record(f"{spec}/grad{suffix}", g, spec=spec, method="gradient_free_run",
                       mu=None, width_scale=ws, linear=linear, info=info,
                       start=f"{spec}/rls_tuned{suffix}")
                g, info = grad_train(m, data, cfg)
                table.grad_info[f"{spec}/adam{suffix}"] = info
                record(f"{spec}/adam{suffix}", g, spec=spec, method="grad_truncated", mu=None,
                       width_scale=ws, linear=linear, info=info,
                       start=f"{spec}/rls_tuned{suffix}")
        if spec == cfg.specs[0]:
            m0 = table.models[f"{spec}/rls_tuned"]
            g, info = grad_ms(m0, data, cfg)
            table.grad_info[f"{spec}/grad_ms"] = info
            record(f"{spec}/grad_ms", g, spec=spec, method="grad_multiple_shooting", mu=None,
                   width_scale=table.rows_by[f"{spec}/rls_tuned"]["width_scale"],
                   linear=False, info=info, start=f"{spec}/rls_tuned")
            # noisy training (the reproduce pipeline's data), tail and no tail
            for linear in (False, True) if cfg.noisy_rows else ():
                suffix = "_linear" if linear else ""
                m, ws, _ = fit_tuned(data, h, spec, key, cfg, linear=linear, train="train_noisy")
                record(f"{spec}/noisy/rls_tuned{suffix}", m, spec=spec, method="rls", mu=1.0,
                       width_scale=ws, linear=linear, train="train_noisy")
                g, info = lm_train(m, data, cfg, train="train_noisy")
                record(f"{spec}/noisy/grad{suffix}", g, spec=spec, method="gradient_free_run",
                       mu=None, width_scale=ws, linear=linear, train="train_noisy", info=info,
                       start=f"{spec}/noisy/rls_tuned{suffix}")


def metric_rows(table: Table, key) -> None:
    """The generalised-RBF rows: lags `cfg.metric_spec`, linear tail, RLS start
    (`<label>/rls_tuned_linear`), then a trainable (d, d) metric P = I at the start and
    `cfg.metric_steps` Adam steps at `cfg.metric_lr` with outputs weighted by
    `cfg.metric_weights` (`<label>/grad_metric_linear`)."""
    import equinox as eqx

    import fdi
    from fdi._models._rbf import with_metric

    data, cfg = table.data, table.cfg
    spec_m = fdi.RegressorSpec(*cfg.metric_spec)
    label = "i" + "".join(map(str, spec_m.input_lags)) + "_o" + "".join(
        map(str, spec_m.output_lags))
    m, ws, scores = fit_tuned(data, cfg.hidden, spec_m, key, cfg, linear=True)
    r = table.record(f"{label}/rls_tuned_linear", m, spec=label, method="rls", mu=1.0,
                     width_scale=ws, linear=True)
    r["width_scores_validation"] = scores
    m0 = eqx.tree_at(lambda x: x.net, m, with_metric(m.net, "full"))
    cfg_m = dataclasses.replace(cfg, grad_steps=cfg.metric_steps, grad_lr=cfg.metric_lr,
                                grad_eval_every=cfg.metric_eval_every)
    g, info = grad_train(m0, data, cfg_m, output_weights=cfg.metric_weights)
    table.grad_info[f"{label}/grad_metric_linear"] = info
    table.record(f"{label}/grad_metric_linear", g, spec=label, method="grad_truncated_metric",
                 mu=None, width_scale=ws, linear=True, info=info,
                 start=f"{label}/rls_tuned_linear")


def figure_models(table: Table) -> tuple[str, str]:
    """The model the figures show (best validation score among the noise-free rows of the
    first lag reading) and the best RLS row among them: `(main_name, best_rls)`."""
    cands = [r for r in table.rows
             if r["spec"] == table.cfg.specs[0] and r["training_noise"] == 0.0]

    def val_score(r):
        return score([r["mae_free_run_validation"][o] or np.inf for o in OUTPUTS])

    main_name = min(cands, key=val_score)["name"]
    best_rls = min((r for r in cands if r["method"] == "rls"), key=val_score)["name"]
    return main_name, best_rls
