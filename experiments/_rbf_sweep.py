"""The RBF-model study's sweep over hidden units (`experiments.rbf_model`): test-seed
free-run MAE of the first lag reading's RLS rows (tuned width, with and without the linear
tail, noise-free and noisy training) and, if `cfg.sweep_grad`, the pure RBF row's
Levenberg–Marquardt free-run fit (`grad`, `fdi.fit_free_run`), at every
`cfg.hidden_sweep` point; the Table 5 models are reused at `cfg.hidden`."""

from __future__ import annotations

from experiments._rbf_rows import Table
from experiments._rbf_scores import errors, named
from experiments._rbf_train import fit_tuned, lm_train


def hidden_sweep(table: Table, key) -> tuple[dict, list[str]]:
    """Returns `(sweep, labels)`: `sweep` holds "hidden" (the points), per label the named
    MAE per point, "width_scale" (the picked width factor per RLS label and point) and
    "extra_seeds" (per label and point, or None without extra test sets); `labels` lists the
    curves."""
    data, cfg, extra = table.data, table.cfg, table.extra
    spec0 = cfg.specs[0]
    variants = [("rls_tuned", False, "train"), ("rls_tuned_linear", True, "train")]
    if cfg.noisy_rows:
        variants += [("noisy_rls_tuned", False, "train_noisy"),
                     ("noisy_rls_tuned_linear", True, "train_noisy")]
    labels = [v[0] for v in variants] + (["grad"] if cfg.sweep_grad else [])
    sweep = {"hidden": list(cfg.hidden_sweep), **{lab: [] for lab in labels},
             "width_scale": {v[0]: [] for v in variants},
             "extra_seeds": {lab: [] for lab in labels} if extra else None}

    def add(label, m, ws=None):
        mae = errors(m, *data["test"])["mae"]
        sweep[label].append(named(mae))
        if ws is not None:
            sweep["width_scale"][label].append(ws)
        if extra:
            sweep["extra_seeds"][label].append(table.extra_stats(m))
        return f" {label} " + " ".join(f"{x:.4f}" for x in mae)

    table.say("MAE vs hidden units (paper_text, mu = 1, width factor picked on validation)")
    for h in cfg.hidden_sweep:
        line = f"  H = {h:3d}:"
        for label, linear, train in variants:
            name = f"{spec0}/{'noisy/' if train == 'train_noisy' else ''}" \
                   f"{label.removeprefix('noisy_')}"
            if h == cfg.hidden and name in table.models:
                m, ws = table.models[name], table.rows_by[name]["width_scale"]
            else:
                m, ws, _ = fit_tuned(data, h, spec0, key, cfg, linear=linear, train=train)
            line += add(label, m, ws)
            if cfg.sweep_grad and label == "rls_tuned":
                name_g = f"{spec0}/grad"
                g = table.models[name_g] if h == cfg.hidden and name_g in table.models else \
                    lm_train(m, data, cfg)[0]
                line += " |" + add("grad", g) + " |"
        table.say(line)
    return sweep, labels
