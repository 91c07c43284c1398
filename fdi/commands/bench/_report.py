"""Tables, ratios, targets and the plot of `mvem-fdi bench` (split from `bench.py`).

Ratios: the headline ones are per core and in one dtype (SciPy float64 on one core
against our best float64 row that meets the accuracy contract, per device; NumPy RK4
against `rk4_40`, the same steps, per device); then the best row against `rk4_40` and the
plain-Diffrax row; cross-dtype ratios last (secondary).
"""

from __future__ import annotations

from pathlib import Path

DTYPES = ("float32", "float64")
DEVICES = (1, 2)
ACCURACY_SUBSET = 64  # scenarios of each timed batch checked against the adaptive path
TARGETS = {"float32": 1e6, "float64": 4e5}  # samples/s at batch 1024, both cores
CONTRACT = 1e-3  # the accuracy contract: relative error against the adaptive path

def pick(rows, impl, dtype, dev, b=1024):
    for r in rows:
        if (r["implementation"], r["dtype"], r["devices"], r["batch"]) == (impl, dtype, dev, b):
            return r
    return None


def best_accurate(rows, dtype, dev, b=1024):
    """The fastest row meeting the contract (accuracy_on_timed <= 1e-3) at (dtype, dev, b)."""
    ok = [r for r in rows if (r["dtype"], r["devices"], r["batch"]) == (dtype, dev, b)
          and r.get("accuracy_on_timed") is not None and r["accuracy_on_timed"] <= CONTRACT]
    return max(ok, key=lambda r: r["samples_per_s"]) if ok else None


def ratios(rows, base) -> dict:
    """Headline ratios: per core and in the same dtype (SciPy float64 runs on one core;
    ours per device, float64; NumPy RK4 against rk4_40, the same steps). Then the rows
    against rk4_40 and the plain-Diffrax row, and cross-dtype ratios (secondary)."""
    scipy = base["scipy_per_sample"]
    numpy_rk4 = base["numpy_fixed_step"]["samples_per_s"]
    head, rel, cross = {}, {}, {}
    for dev in DEVICES:
        tag = f"{dev}dev_b1024"
        best64 = best_accurate(rows, "float64", dev)
        rk64 = pick(rows, "rk4_40", "float64", dev)
        if best64:
            per_dev = best64["samples_per_s"] / dev
            head[f"best_f64_per_device_vs_scipy_rk45_one_core_{tag}"] = (
                per_dev / scipy["RK45"]["samples_per_s"])
            head[f"best_f64_per_device_vs_scipy_lsoda_one_core_{tag}"] = (
                per_dev / scipy["LSODA"]["samples_per_s"])
        if rk64:
            head[f"rk4_40_f64_per_device_vs_numpy_rk4_40_{tag}"] = (
                rk64["samples_per_s"] / dev / numpy_rk4)
        for dtype in DTYPES:
            best, rk = best_accurate(rows, dtype, dev), pick(rows, "rk4_40", dtype, dev)
            dfx_rows = [r for r in rows if r["implementation"].startswith("diffrax")
                        and (r["dtype"], r["devices"], r["batch"]) == (dtype, dev, 1024)]
            if best and rk:
                rel[f"best_accurate_vs_rk4_40_{dtype}_{tag}"] = (
                    best["samples_per_s"] / rk["samples_per_s"])
                rel[f"best_accurate_implementation_{dtype}_{tag}"] = best["implementation"]
            if best and dfx_rows:
                rel[f"best_accurate_vs_diffrax_{dtype}_{tag}"] = (
                    best["samples_per_s"] / dfx_rows[0]["samples_per_s"])
            if best and dtype == "float32":
                cross[f"best_f32_vs_scipy_rk45_f64_{tag}"] = (
                    best["samples_per_s"] / scipy["RK45"]["samples_per_s"])
                cross[f"best_f32_vs_numpy_rk4_f64_{tag}"] = best["samples_per_s"] / numpy_rk4
    for dtype in DTYPES:
        one, two = best_accurate(rows, dtype, 1), best_accurate(rows, dtype, 2)
        if one and two and one["implementation"] == two["implementation"]:
            rel[f"two_devices_speedup_{dtype}_b1024"] = (
                two["samples_per_s"] / one["samples_per_s"])
    return {"headline_same_dtype_per_core": head, "against_references": rel,
            "cross_dtype_secondary": cross}


def targets(rows, acc, grad) -> dict:
    out = {}
    dev = max((r["devices"] for r in rows), default=1)
    for dtype, target in TARGETS.items():
        best = best_accurate(rows, dtype, dev)
        got = best["samples_per_s"] if best else None
        out[f"{dtype}_b1024_{dev}dev"] = {
            "target_samples_per_s": target, "measured": got,
            "implementation": best["implementation"] if best else None,
            "met": None if got is None else bool(got >= target)}
    best, rk = best_accurate(rows, "float32", dev), pick(rows, "rk4_40", "float32", dev)
    if best and rk:
        r = best["samples_per_s"] / rk["samples_per_s"]
        out[f"best_accurate_ge_2x_rk4_40_float32_b1024_{dev}dev"] = {
            "ratio": r, "met": bool(r >= 2.0), "goal_4x_met": bool(r >= 4.0)}
    comp = [x["compile_s"] + x["lower_s"] for x in rows
            if not x["implementation"].startswith("diffrax")]
    out["compile_le_20s"] = {"max_lower_plus_compile_s": max(comp) if comp else None,
                             "met": bool(comp) and max(comp) <= 20.0}
    out["accuracy_contract_1e-3"] = {d: {"worst": acc[d]["worst"],
                                         "met": acc[d]["meets_contract"]}
                                     for d in DTYPES if d in acc}
    for name in ("mvem_closed_loop", "rbf_free_run"):
        g = grad.get(name, {})
        if "reverse_ratio" in g:
            out[f"{name}_reverse_ratio_le_5"] = {"ratio": g["reverse_ratio"],
                                                 "met": bool(g["reverse_ratio"] <= 5.0)}
    rmin = pick(rows, "rk4_min", "float32", dev)
    if best and rmin:
        fast = pick(rows, "batched_exprk4", "float32", dev)
        if fast:
            r = fast["samples_per_s"] / rmin["samples_per_s"]
            out[f"exprk4_ge_2x_rk4_min_float32_b1024_{dev}dev"] = {
                "ratio": r, "met": bool(r >= 2.0), "goal_4x_met": bool(r >= 4.0),
                "rk4_min_steps_per_sample": rmin["steps_per_sample"],
                "both_meet_contract": bool(fast["accuracy_on_timed"] <= CONTRACT
                                           and rmin["accuracy_on_timed"] <= CONTRACT)}
    return out


def markdown(res) -> str:
    lines = ["# mvem-fdi bench", "",
             f"{res['machine']['cpu_model']}, {res['machine']['cpu_count']} CPUs, "
             f"{res['machine']['jax_backend']}; load average {res['load_average_before']} "
             f"before, {res['load_average_after']} after. jax {res['versions']['jax']}, "
             f"diffrax {res['versions']['diffrax']}.", "",
             "## Closed-loop rollout (scenario-samples/s; 0.1-s samples)", "",
             "`accuracy_on_timed`: worst relative error of the seven states against an "
             "adaptive solve (Tsit5, rtol 1e-10) on every sample of (up to) "
             f"{ACCURACY_SUBSET} seeded scenarios of the timed batch, wide-open-throttle "
             "and faulty ones included (contract: 1e-3).", "",
             "| implementation | batch | dtype | devices | steps/sample | samples/s (best) | "
             "median | samples/CPU-s | accuracy_on_timed | lower+compile s | first run s | "
             "run s (best) |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    fmt = lambda x, f: "n/a" if x is None else format(x, f)
    for r in res["rollout"]:
        lines.append(
            f"| {r['implementation']} | {r['batch']} | {r['dtype']} | {r['devices']} | "
            f"{fmt(r['steps_per_sample'], 'd') if r['steps_per_sample'] else 'adaptive'} | "
            f"{r['samples_per_s']:.3g} | {r['samples_per_s_median']:.3g} | "
            f"{r.get('samples_per_cpu_s', float('nan')):.3g} | "
            f"{fmt(r.get('accuracy_on_timed'), '.1e')} | "
            f"{r['lower_s'] + r['compile_s']:.1f} | "
            f"{r['first_run_s']:.2f} | {r['run_s']:.3f} |")
    b = res["baselines"]
    lines += ["", "## Baselines (same run, same model)", "",
              "| baseline | samples/s | measured on | max rel. diff vs JAX fast path |",
              "|---|---:|---|---:|"]
    for m in ("RK45", "LSODA"):
        s = b["scipy_per_sample"][m]
        lines.append(f"| SciPy solve_ivp {m} per sample (rtol 1e-6) | {s['samples_per_s']:.3g}"
                     f" | {s['scenarios']} x {s['samples']} (extrapolated) | "
                     f"{s['max_rel_diff_vs_jax_fast_f64']:.1e} |")
    n = b["numpy_fixed_step"]
    lines.append(f"| NumPy RK4 vectorised, {n['rk4_steps_per_sample']} steps/sample | "
                 f"{n['samples_per_s']:.3g} | {n['batch']} x {n['samples']} (extrapolated) | "
                 f"{n['max_rel_diff_vs_jax_fast_f64']:.1e} |")
    lines += ["", "## Ratios", ""]
    for group, vals in res["ratios"].items():
        lines += [f"- {group}:"] + [f"  - {k}: {v:.3g}" if isinstance(v, float) else
                                    f"  - {k}: {v}" for k, v in vals.items()]
    a = res["accuracy"]
    lines += ["", f"## Accuracy against the adaptive path ({a.get('scenarios', 0)} x "
              f"{a.get('samples', 0)})", ""]
    if "skipped" in a:
        lines.append(f"- skipped: {a['skipped']}")
    for d in [k for k in a if k.endswith(DTYPES)]:
        lines.append(f"- {d}: worst {a[d]['worst']:.2e} "
                     f"({', '.join(f'{k} {v:.1e}' for k, v in a[d]['max_rel_error'].items())})")
    lines += ["", "## Targets", ""] + [f"- {k}: {v}" for k, v in res["targets"].items()]
    if "rows" in res["rls"]:
        lines += ["", "## RLS (fdi.fit_rls, float64)", "", "| units | samples | run s | "
                  "first call s |", "|---:|---:|---:|---:|"]
        lines += [f"| {r['hidden']} | {r['samples']} | {r['run_s']:.4f} | "
                  f"{r['first_call_s']:.2f} |" for r in res["rls"]["rows"]]
    lines += ["", "## Gradient step vs forward rollout", ""]
    for k, v in res["grad_epoch"].items():
        if "reverse_ratio" in v:
            f, r = v["forward"], v["reverse"]
            mem = lambda e: "n/a" if e["memory"].get("peak_mib") is None else (
                f"{e['memory']['peak_mib']:.1f} MiB")
            lines.append(f"- {k} ({v['parameters']} parameters, {v['samples']} samples): "
                         f"forward {f['run_s']:.3f} s (compile {f['compile_s']:.1f} s, "
                         f"{mem(f)}), reverse {r['run_s']:.3f} s (compile "
                         f"{r['compile_s']:.1f} s, {mem(r)}): reverse_ratio "
                         f"{v['reverse_ratio']:.1f} (CPU time {v['reverse_ratio_cpu']:.1f})")
            for name in ("reverse_uncheckpointed", "forward_mode_all_params"):
                if name in v:
                    lines.append(f"  - {name}: {v[name]['run_s']:.3f} s, ratio "
                                 f"{v[name]['ratio']:.1f}, {mem(v[name])}")
        else:
            lines.append(f"- {k}: {v}")
    pm = res["peak_memory"]
    lines += ["", f"Peak memory (max RSS): this process {pm['self_max_rss_mib']:.0f} MiB, "
              f"workers {pm['children_max_rss_mib']:.0f} MiB.", ""]
    return "\n".join(lines)


def plot(res, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    keys = sorted({(r["implementation"], r["dtype"], r["devices"]) for r in res["rollout"]})
    for impl, dtype, dev in keys:
        rs = sorted((r for r in res["rollout"] if (r["implementation"], r["dtype"],
                                                   r["devices"]) == (impl, dtype, dev)),
                    key=lambda r: r["batch"])
        ax.plot([r["batch"] for r in rs], [r["samples_per_s"] for r in rs],
                marker="o" if impl.startswith("batched") else "s",
                ls="-" if dev == 1 else "--", label=f"{impl} {dtype} {dev} dev")
    b = res["baselines"]
    for name, v, c in (("SciPy RK45 per sample", b["scipy_per_sample"]["RK45"], "k"),
                       ("SciPy LSODA per sample", b["scipy_per_sample"]["LSODA"], "0.4"),
                       ("NumPy RK4 vectorised", b["numpy_fixed_step"], "C7")):
        ax.axhline(v["samples_per_s"], color=c, ls=":", lw=1)
        ax.text(1, v["samples_per_s"] * 1.15, name, fontsize=7, color=c)
    for dtype, t in TARGETS.items():
        ax.axhline(t, color="C3", lw=0.6, alpha=0.5)
        ax.text(1, t * 1.1, f"target {dtype} (1024, 2 cores)", fontsize=7, color="C3")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch (scenarios)")
    ax.set_ylabel("scenario-samples / s")
    ax.set_title("closed-loop rollout throughput")
    ax.legend(fontsize=7, loc="lower right")
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def readme_table(res) -> str:
    """The README's performance table, rendered from a bench result (the committed
    `docs/bench/bench.json`; `tests/test_bench.py` keeps the README in step with it):
    every implementation at the largest timed batch on the most devices, samples/s per
    dtype, steps per sample and `accuracy_on_timed`, then the gradient ratios."""
    rows = res["rollout"]
    dev = max(r["devices"] for r in rows)
    b = 1024 if any(r["batch"] == 1024 for r in rows) else max(r["batch"] for r in rows)
    sel = [r for r in rows if (r["devices"], r["batch"]) == (dev, b)]
    impls = list(dict.fromkeys(r["implementation"] for r in sel))
    g3 = lambda x: "n/a" if x is None else f"{x:.3g}"
    e2 = lambda x: "n/a" if x is None else f"{x:.1e}"
    lines = [f"Batch {b} x {sel[0]['samples']} samples, {dev} device(s):", "",
             "| implementation | steps/sample | float32 samples/s | float64 samples/s | "
             "accuracy_on_timed f32 / f64 |", "|---|---:|---:|---:|---:|"]
    for impl in impls:
        by = {r["dtype"]: r for r in sel if r["implementation"] == impl}
        any_r = next(iter(by.values()))
        steps = any_r["steps_per_sample"] or "adaptive"
        sps = [g3(by[d]["samples_per_s"]) if d in by else "n/a" for d in DTYPES]
        acc = [e2(by[d]["accuracy_on_timed"]) if d in by else "n/a" for d in DTYPES]
        lines.append(f"| `{impl}` | {steps} | {sps[0]} | {sps[1]} | {acc[0]} / {acc[1]} |")
    lines.append("")
    for name, g in res["grad_epoch"].items():
        if "reverse_ratio" in g:
            lines.append(f"- `grad_epoch.{name}.reverse_ratio`: {g['reverse_ratio']:.3g} "
                         f"({g['parameters']} parameters, {g['samples']} samples; reverse "
                         f"peak {g3(g['reverse']['memory'].get('peak_mib'))} MiB)")
        else:
            lines.append(f"- `grad_epoch.{name}`: not measured in this run")
    fast = next((r for r in sel if r["implementation"] == "batched_exprk4"
                 and r["dtype"] == "float32"), None)
    rmin = next((r for r in sel if r["implementation"] == "rk4_min"
                 and r["dtype"] == "float32"), None)
    if fast and rmin:
        lines.append(f"- `batched_exprk4` / `rk4_min` (float32): "
                     f"{fast['samples_per_s'] / rmin['samples_per_s']:.3g}")
    return "\n".join(lines)
