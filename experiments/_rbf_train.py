"""The RBF-model study's trainers (`experiments.rbf_model`): RLS with the width factor
picked on validation, the library's Levenberg–Marquardt free-run fit (`fdi.fit_free_run`,
the main pipeline's "gradient_free_run" training) with the iterate kept on validation,
Adam through the truncated-window free-run loss with early stopping on validation, and
the library's multiple-shooting trainer."""

from __future__ import annotations

import time

import numpy as np

from experiments._rbf_scores import errors, score


def fit_tuned(data, hidden, spec, key, cfg, *, linear, mu=1.0, train="train"):
    """RLS with the width factor picked on validation; returns (model, factor, scores)."""
    import fdi

    u, y = data[train]
    best, scores = None, {}
    for ws in cfg.width_grid:
        m = fdi.fit_narx_rls(u, y, hidden, spec, key=key, mu=mu, width_scale=float(ws),
                             n_init=cfg.kmeans_restarts, linear=linear)
        s = score(errors(m, *data["val"])["mae"])
        scores[str(ws)] = s if np.isfinite(s) else None
        if best is None or s < best[0]:
            best = (s, ws, m)
    return best[2], float(best[1]), scores


def lm_train(model, data, cfg, *, train="train"):
    """`fdi.fit_free_run` from `model` (Levenberg–Marquardt on the free-run residuals over
    the whole record, as the main pipeline's "gradient_free_run"; every network array
    trained, one width per unit), the iterate with the lowest validation free-run score
    kept (the start included). Returns (model, info)."""
    import jax

    import fdi

    u, y = data[train]
    t = time.perf_counter()
    fitted, rec = fdi.fit_free_run(model, u, y, validation=data["val"],
                                   horizons=cfg.lm_horizons, iterations=cfg.lm_iterations,
                                   l1_scale=cfg.lm_l1_scale)
    jax.block_until_ready(fitted)
    wall_s = time.perf_counter() - t
    val = np.asarray(rec.validation)
    info = {"loss": "free_run_lm", "method": "Levenberg-Marquardt on the free-run residuals "
            "(fdi.fit_free_run)", "horizons": list(cfg.lm_horizons),
            "iterations": list(cfg.lm_iterations), "l1_scale": cfg.lm_l1_scale,
            "best_step": int(rec.best_iteration),
            "start_validation": float(rec.start_validation),
            "val_curve": [(i + 1, float(v) if np.isfinite(v) else None)
                          for i, v in enumerate(val)],
            "wall_s_incl_compile": wall_s, "history": np.asarray(rec.loss)}
    return fitted, info


def grad_train(model, data, cfg, *, train="train", output_weights=None):
    """Adam on the truncated-window free-run loss from `model`; every array of the network
    trains (the library's `train_narx_grad` keeps a linear tail frozen, and has no early
    stopping). Returns (best model on validation, info)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import jax.tree_util as jtu
    import optax

    import fdi

    u, y = (jnp.asarray(a) for a in data[train])
    filt = jtu.tree_map(lambda _: False, model)
    filt = eqx.tree_at(lambda m: m.net, filt, jtu.tree_map(eqx.is_inexact_array, model.net))
    diff, static = eqx.partition(model, filt)
    steps = cfg.grad_steps
    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.grad_lr, min(cfg.grad_warmup, steps // 3),
                                               steps, 0.1 * cfg.grad_lr)
    opt = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(sched))
    opt_state = opt.init(diff)

    @eqx.filter_jit
    def step(diff, opt_state):
        def loss(d):
            return fdi.simulation_loss(eqx.combine(d, static), u, y, loss="truncated",
                                       window=cfg.grad_window, output_weights=output_weights)

        value, grads = jax.value_and_grad(loss)(diff)
        updates, opt_state = opt.update(grads, opt_state, diff)
        diff = eqx.apply_updates(diff, updates)
        # widths stay positive (the same projection as the library trainer)
        diff = eqx.tree_at(lambda m: m.net.widths, diff, jnp.maximum(diff.net.widths, 1e-4))
        return diff, opt_state, value

    best = (score(errors(model, *data["val"])["mae"]), 0, model)
    history, val_curve, t_steps = np.empty(steps), [(0, best[0])], 0.0
    t0 = time.perf_counter()
    for i in range(steps):
        t = time.perf_counter()
        diff, opt_state, value = step(diff, opt_state)
        history[i] = float(value)  # also waits for the step
        if i == 0:
            compile_s = time.perf_counter() - t0
        else:
            t_steps += time.perf_counter() - t
        if (i + 1) % cfg.grad_eval_every == 0 or i + 1 == steps:
            m = eqx.combine(diff, static)
            s = score(errors(m, *data["val"])["mae"])
            val_curve.append((i + 1, s))
            if s < best[0]:
                best = (s, i + 1, m)
    info = {"loss": "truncated", "window": cfg.grad_window, "steps": steps, "lr": cfg.grad_lr,
            "output_weights": None if output_weights is None else list(output_weights),
            "best_step": best[1], "compile_and_first_step_s": compile_s,
            "step_s": t_steps / max(steps - 1, 1),
            "val_curve": [(k, s if np.isfinite(s) else None) for k, s in val_curve],
            "history": history}
    return best[2], info


def grad_ms(model, data, cfg):
    """The library trainer, multiple shooting, fixed steps (no early stopping)."""
    import optax

    import fdi

    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.grad_lr,
                                               min(cfg.grad_warmup, cfg.ms_steps // 3),
                                               cfg.ms_steps, 0.1 * cfg.grad_lr)
    opt = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(sched))
    u, y = data["train"]
    kw = dict(optimizer=opt, loss="multiple_shooting", window=cfg.ms_window)
    t = time.perf_counter()
    fdi.train_narx_grad(model, u, y, steps=1, **kw)  # compiles the step (same optimizer)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    trained, history = fdi.train_narx_grad(model, u, y, steps=cfg.ms_steps, **kw)
    step_s = (time.perf_counter() - t) / max(cfg.ms_steps, 1)
    return trained, {"loss": "multiple_shooting", "window": cfg.ms_window,
                     "steps": cfg.ms_steps, "lr": cfg.grad_lr, "best_step": cfg.ms_steps,
                     "compile_and_first_step_s": compile_s, "step_s": step_s,
                     "history": history, "note": "fdi.train_narx_grad; a linear tail, if "
                     "any, stays frozen there; last step kept"}
