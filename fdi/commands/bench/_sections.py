"""The baselines and the other sections of `mvem-fdi bench`: SciPy `solve_ivp` and
NumPy RK4 on the same scenarios, the kernel's accuracy, RLS timings, and one gradient
step through a rollout against one forward rollout."""

from __future__ import annotations

import time

import numpy as np

from ._report import DTYPES
from ._setup import DT, N_SAMPLES, _integrator, _jax_setup, _model, _rk4_40, _scenarios, _time

# --------------------------------------------------------------------------- baselines


def baselines(n_scipy_scenarios, n_scipy_samples, numpy_batch, numpy_samples, seed,
              reference_batch=1024, reference_samples=N_SAMPLES,
              steps_per_second: int | None = None) -> tuple[dict, object]:
    """SciPy per-sample and NumPy fixed-step RK4 on the same model and scenarios (healthy
    engine, PRBS-excited RAS schedules). Also returns the JAX float64 rollout of those
    scenarios (the accuracy check reuses it)."""
    jax = _jax_setup()
    import mvem_jax as mj

    simulate_closed_loop_batch = mj.simulate_closed_loop_batch

    from . import _numpy_mvem as nm

    del steps_per_second  # the NumPy RK4 takes the rk4_40 row's steps
    P, C = _model(np.float64)
    integrator = _rk4_40()
    n_sub = integrator.substeps(DT)
    n = max(n_scipy_samples, numpy_samples)
    b = max(n_scipy_scenarios, numpy_batch)
    th, off, _ = _scenarios(b, n, seed, np.float64)
    # Healthy engine (the NumPy model has no faults); the JAX run gives the initial
    # steady states and the outputs to compare with.
    tr = simulate_closed_loop_batch(P, C, th, fuel_offset_kg_s=off, dt=DT, record="full",
                                    integrator=integrator)
    y0 = np.stack([np.asarray(leaf[:, 0]) for leaf in jax.tree.leaves(tr.state)])
    ref = np.asarray(tr.y_meas)
    table = (np.asarray(C.table.angles_deg), np.asarray(C.table.fuel_kg_s))
    jax_run = (th, off, tr, integrator)
    th, off = np.asarray(th), np.asarray(off)
    gains = tuple(float(getattr(C.gains, g)) for g in ("kp", "ti", "td"))

    out = {"scipy_per_sample": {}, "numpy_fixed_step": {}}
    runs = {}
    for method in ("RK45", "LSODA"):
        t0 = time.perf_counter()
        nfev, err = 0, 0.0
        for s in range(n_scipy_scenarios):
            ym, _, nf = nm.closed_loop_scipy(th[s, :n_scipy_samples], off[s, :n_scipy_samples],
                                             y0[:, s], table, dt=DT, method=method,
                                             gains=gains)
            nfev += nf
            err = max(err, float(np.max(np.abs(ym - ref[s, :n_scipy_samples])
                                        / np.abs(ref[s, :n_scipy_samples]))))
        wall = time.perf_counter() - t0
        total = n_scipy_scenarios * n_scipy_samples
        runs[method] = total / wall
        out["scipy_per_sample"][method] = {
            "samples_per_s": total / wall, "wall_s": wall, "scenarios": n_scipy_scenarios,
            "samples": n_scipy_samples, "rtol": 1e-6, "atol": nm.ATOL.tolist(),
            "rhs_evaluations_per_sample": nfev / total,
            "max_rel_diff_vs_jax_fast_f64": err,
            "extrapolated_s_for_reference": reference_batch * reference_samples * wall / total,
        }
    out["scipy_per_sample"].update(
        samples_per_s=runs["RK45"], method="RK45 (LSODA beside it)",
        note=(f"measured on {n_scipy_scenarios} scenario(s) x {n_scipy_samples} samples, one "
              "solve_ivp call per 0.1-s sample, one core; extrapolated_s_for_reference = "
              f"the time for {reference_batch} x {reference_samples} samples at that rate"))

    t0 = time.perf_counter()
    ym, _ = nm.closed_loop_rk4(th[:numpy_batch, :numpy_samples], off[:numpy_batch,
                                                                       :numpy_samples],
                               y0[:, :numpy_batch], table, n_sub=n_sub, dt=DT, gains=gains)
    wall = time.perf_counter() - t0
    total = numpy_batch * numpy_samples
    out["numpy_fixed_step"] = {
        "samples_per_s": total / wall, "solver_steps_per_s": total * n_sub / wall,
        "wall_s": wall, "batch": numpy_batch, "samples": numpy_samples,
        "rk4_steps_per_sample": n_sub,
        "max_rel_diff_vs_jax_fast_f64": float(np.max(np.abs(ym - ref[:numpy_batch,
                                                                       :numpy_samples])
                                                     / np.abs(ref[:numpy_batch,
                                                                  :numpy_samples]))),
        "extrapolated_s_for_reference": reference_batch * reference_samples * wall / total,
        "note": (f"measured on {numpy_batch} scenarios x {numpy_samples} samples (Python loop "
                 "over samples and RK4 steps, NumPy over scenarios), extrapolated"),
    }
    return out, jax_run


# --------------------------------------------------------------------------- accuracy


def accuracy(n_scenarios, n_samples, jax_run, steps_per_second=None) -> dict:
    """The kernel with the default integrator and with rk4_40, float32 and float64,
    against the adaptive Diffrax path (docs/engine.md section 11), on the first `n_scenarios`
    healthy scenarios of `baselines` and `n_samples` samples. (Every rollout row also
    carries `accuracy_on_timed`, on its own timed scenarios, faults included.)"""
    jax = _jax_setup()
    import mvem_jax as mj

    simulate_closed_loop_batch = mj.simulate_closed_loop_batch

    th, off, _, _ = jax_run
    th, off = th[:n_scenarios, :n_samples], off[:n_scenarios, :n_samples]
    P, C = _model(np.float64)
    t0 = time.perf_counter()
    acc = jax.jit(jax.vmap(lambda a, o: mj.simulate_closed_loop(
        P, C, a, fuel_offset_kg_s=o, dt=DT, integrator=mj.ACCURATE)))(th, off)
    acc = jax.block_until_ready(acc)
    acc_s = time.perf_counter() - t0
    res = {"scenarios": n_scenarios, "samples": n_samples, "reference": "mj.ACCURATE "
           "(adaptive Tsit5, rtol 1e-9, atol 1e-11)", "reference_wall_s": acc_s,
           "contract": 1e-3, "reference_ok": bool(np.all(np.asarray(acc.ok)))}
    for label, integrator in (("", _integrator(steps_per_second)), ("rk4_40_", _rk4_40())):
        for dtype in DTYPES:
            Pd, Cd = _model(np.dtype(dtype))
            cast = lambda x: jax.numpy.asarray(x, dtype)
            tr = simulate_closed_loop_batch(Pd, Cd, cast(th), fuel_offset_kg_s=cast(off),
                                            dt=DT, integrator=integrator)
            errs = {}
            for name in ("y_meas", "y_true", "fuel_kg_s", "afr_instant"):
                a = np.asarray(getattr(tr, name), np.float64)
                r = np.asarray(getattr(acc, name))
                errs[name] = float(np.max(np.abs(a - r) / np.maximum(np.abs(r), 1e-300)))
            res[label + dtype] = {"max_rel_error": errs, "worst": max(errs.values()),
                                  "meets_contract": max(errs.values()) <= 1e-3,
                                  "steps_per_sample": integrator.substeps(DT),
                                  "ok": bool(np.all(np.asarray(tr.ok)))}
    return res


# --------------------------------------------------------------------------- RLS, gradients


def rls_timings(units, n_samples, repeats, seed) -> dict:
    jax = _jax_setup()
    import jax.numpy as jnp

    import fdi

    fit_rls = fdi.fit_rls
    rng = np.random.default_rng(seed)
    rows = []
    for h in units:
        phi = jnp.asarray(np.concatenate([rng.uniform(0, 1, (n_samples, h)),
                                          np.ones((n_samples, 1))], axis=1))
        y = jnp.asarray(rng.uniform(0, 1, (n_samples, 4)))
        t0 = time.perf_counter()
        jax.block_until_ready(fit_rls(phi, y).w)
        first = time.perf_counter() - t0
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fit_rls(phi, y).w)
            runs.append(time.perf_counter() - t0)
        rows.append({"hidden": h, "features": h + 1, "outputs": 4, "samples": n_samples,
                     "dtype": "float64", "first_call_s": first, "run_s": min(runs),
                     "run_median_s": float(np.median(runs)), "repeats": repeats})
    return {"rows": rows, "function": "fdi.fit_rls (lax.scan, one call per fit)"}


def _timed_entry(fn, args, repeats) -> dict:
    """Compile and run times apart (block_until_ready), CPU time, and memory."""
    cpu, mem = [], {}
    low, comp, first, runs, out = _time(fn, args, repeats, cpu, mem)
    return {"lower_s": low, "compile_s": comp, "first_run_s": first, "run_s": min(runs),
            "run_median_s": float(np.median(runs)), "cpu_s": min(cpu), "repeats": len(runs),
            "memory": mem}, out


def _ratio_section(what, loss, theta, repeats, extra=()) -> dict:
    """One forward evaluation of `loss` against its reverse-mode gradient (`jax.grad`)
    in the same run, plus `extra`: (name, function of theta) rows timed the same way."""
    jax = _jax_setup()
    fwd, _ = _timed_entry(loss, (theta,), repeats)
    rev, g = _timed_entry(jax.grad(loss), (theta,), repeats)
    out = {"what": what, "parameters": int(theta.size), "forward": fwd, "reverse": rev,
           "reverse_ratio": rev["run_s"] / fwd["run_s"],
           "reverse_ratio_cpu": rev["cpu_s"] / fwd["cpu_s"],
           "target_reverse_ratio_le": 5.0}
    for name, fn in extra:
        row, g2 = _timed_entry(fn, (theta,), repeats)
        row["ratio"] = row["run_s"] / fwd["run_s"]
        row["max_rel_diff_vs_reverse"] = float(np.max(np.abs(np.asarray(g2) - np.asarray(g)))
                                               / np.max(np.abs(np.asarray(g))))
        out[name] = row
    return out


def grad_epoch(repeats, seed, jax_run, mvem=True) -> dict:
    """Reverse-mode gradients through 2070-sample rollouts against one forward rollout,
    measured in the same run, on the first scenario of `jax_run` (from `baselines`):
    the closed-loop MVEM (d mean((AFR - 14.7)^2) / d every `EngineParams` field, through
    `simulate_closed_loop` with its default `checkpoint_every`, the linearised scan, beside
    the plain scan's gradient and forward mode; skipped with `mvem=False`: its gradient
    compiles in about a minute) and the free run of the 15-unit RBF model
    (`fdi.simulation_loss`, d / d every RBF parameter)."""
    jax = _jax_setup()
    import equinox as eqx
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    import fdi
    import mvem_jax as mj

    P, C = _model(np.float64)
    th, off, tr, _ = jax_run
    th, off = th[0], off[0]
    n_samples = int(th.shape[0])
    out = {}
    if not mvem:
        out["mvem_closed_loop"] = {"skipped": "quick mode (the gradient compiles in ~1 min)"}
    else:
        flat, unravel = ravel_pytree(P)

        def closed_loop(every):
            def loss(theta):
                tr = mj.simulate_closed_loop(unravel(theta), C, th, fuel_offset_kg_s=off,
                                             dt=DT, checkpoint_every=every)
                return jnp.mean((tr.y_meas[:, 3] - 14.7) ** 2)
            return loss

        loss = closed_loop("sqrt")
        out["mvem_closed_loop"] = {
            **_ratio_section(
                "d mean((AFR - 14.7)^2) / d EngineParams (every field, raveled) through "
                "mj.simulate_closed_loop (default integrator, checkpoint_every='sqrt': the "
                "linearised scan, per-sample Jacobians vmapped over blocks of ceil(sqrt(N)) "
                "samples), one scenario", loss, flat, repeats,
                extra=(("reverse_uncheckpointed", jax.grad(closed_loop(None))),
                       ("forward_mode_all_params", jax.jacfwd(loss)))),
            "samples": n_samples}
    u = jnp.stack([tr.throttle_deg[0], tr.fuel_kg_s[0]], axis=1)
    y = tr.y_meas[0]
    if mvem:
        model = fdi.fit_narx_rls(u, y, hidden=15, key=jax.random.key(seed))
    else:  # random centres: no K-means to compile
        model = fdi.init_narx(u, y, hidden=15, key=jax.random.key(seed), centres="random")
    params, static = eqx.partition(model.net, eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)

    def free_run(checkpoint):
        def loss(theta):
            m = eqx.tree_at(lambda m: m.net, model, eqx.combine(unravel(theta), static))
            return fdi.simulation_loss(m, u, y, loss="full", checkpoint=checkpoint)
        return loss

    out["rbf_free_run"] = {
        **_ratio_section(
            "d fdi.simulation_loss(loss='full') / d every RBF parameter (centres, widths, "
            "weights, bias, raveled), 15 units, checkpoint=True (each step "
            "rematerialised)", free_run(True), flat, repeats,
            extra=(("reverse_uncheckpointed", jax.grad(free_run(False))),)),
        "samples": n_samples}
    return out
