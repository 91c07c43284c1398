"""MVEM parameter recovery by gradients through the Diffrax rollout (a study).

A record is simulated with perturbed "true" parameters: open loop, a random amplitude
sequence (RAS) on the throttle, the model-calibrated feed-forward fuel plus a small PRBS on
the fuel for excitation of the film and AFR dynamics. A subset of the parameters is then
recovered from starts 20 % off the truth (random signs), noise-free and with relative
sensor noise, by multiple-shooting and full-trajectory least squares. The report gives,
per run, the estimate, its error, the standard error from the Gauss–Newton Hessian, the
Hessian's eigenvalues and condition number, and the correlations, so that weakly
identifiable parameters show up as what they are.

Run: `python -m experiments.fit_params [--quick]`; `mvem-fdi fit` fits a user's CSV.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import mvem_jax as mj  # noqa: E402

FULL_NAMES = ("V_i", "I_ac", "tau_f", "x_film", "k_b", "m_at1")
QUICK_NAMES = ("I_ac", "tau_f", "x_film[1]", "k_b")
FULL_NOISE = (0.0, 0.001, 0.005)
QUICK_NOISE = (0.0, 0.005)
TRUTH_SPREAD = 0.10  # truth = default · (1 + U(−0.1, 0.1))
START_OFFSET = 0.20  # start = truth · (1 ± 0.2)
FUEL_PRBS_KG_S = 3e-5  # ±5 % of the fuel at 20°, ±1 % at 60°
NOISE_FREE_TARGET = 0.02  # within 2 % for identifiable parameters
IDENTIFIABLE_SE = 0.02  # "identifiable": predicted relative s.e. < 2 % at noise 0.005


def make_dataset(mj, truth, n_samples: int, key, integrator, *, dt: float = 0.1,
                 low_deg: float = 20.0, high_deg: float = 60.0):
    """Open-loop inputs (RAS throttle, calibrated feed-forward + PRBS fuel) and the
    noise-free trajectory of the `truth` engine."""
    import jax

    k_thr, k_fuel = jax.random.split(key)
    throttle = mj.random_amplitude_sequence(k_thr, n_samples, low_deg=low_deg,
                                            high_deg=high_deg, hold_min_samples=10,
                                            hold_max_samples=30)
    table = mj.calibrate_feedforward(mj.EngineParams())  # the nominal model's table
    fuel = table(throttle) + mj.prbs(k_fuel, n_samples, FUEL_PRBS_KG_S, clock_samples=2)
    traj = mj.simulate(truth, throttle, fuel, dt=dt, integrator=integrator)
    if not bool(traj.ok):
        raise RuntimeError("make_dataset: the simulation failed")
    return throttle, fuel, traj


def main(*, quick: bool = False, seed: int = 0, out_dir: str | Path = "results/fit") -> dict:
    """Recover parameters from ±20 % starts, noise-free and noisy; write JSON and a figure.

    **Returns:** the dict written to `OUT_DIR/fit_params.json`.
    """
    import jax
    import numpy as np

    from mvem_jax._fit._api import fit_parameters, parse_names

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = QUICK_NAMES if quick else FULL_NAMES
    noise_levels = QUICK_NOISE if quick else FULL_NOISE
    losses = ("multiple_shooting",) if quick else ("multiple_shooting", "full")
    n_samples = 200 if quick else 600
    # Quick: 10 RK4 steps per sample, accurate to 1e-4 up to 40° (docs/engine.md section 11).
    integrator = mj.Integrator(steps_per_second=100) if quick else mj.Integrator()
    high_deg = 40.0 if quick else 60.0

    rng = np.random.default_rng(seed)
    nominal = mj.EngineParams()
    slots = parse_names(list(names), nominal)
    labels = [s.label for s in slots]
    nominal_v = np.array([float(np.ravel(getattr(nominal, s.name))[s.index or 0])
                          for s in slots])
    truth_v = nominal_v * (1.0 + rng.uniform(-TRUTH_SPREAD, TRUTH_SPREAD, len(slots)))
    signs = rng.choice([-1.0, 1.0], len(slots))
    start_v = truth_v * (1.0 + START_OFFSET * signs)
    truth = dict(zip(labels, truth_v))
    start = dict(zip(labels, start_v))
    truth_params = _params_with(mj, nominal, slots, truth_v)

    key = jax.random.key(seed)
    k_data, k_noise = jax.random.split(key)
    t0 = time.perf_counter()
    throttle, fuel, clean = make_dataset(mj, truth_params, n_samples, k_data, integrator,
                                         high_deg=high_deg)
    print(f"dataset: {n_samples} samples, throttle {float(throttle.min()):.1f}–"
          f"{float(throttle.max()):.1f} deg ({time.perf_counter() - t0:.1f} s)")

    runs = []
    noisy = {}
    for noise in noise_levels:
        if noise > 0:
            traj = mj.simulate(truth_params, throttle, fuel, integrator=integrator,
                               noise=noise, key=jax.random.fold_in(k_noise, int(1e6 * noise)))
        else:
            traj = clean
        noisy[noise] = traj
        for loss in losses:
            t0 = time.perf_counter()
            res = fit_parameters(traj, labels, start=start, truth=truth, loss=loss,
                                 window=20, integrator=integrator, max_steps=100)
            seconds = time.perf_counter() - t0
            print(f"\nloss={loss}, noise={noise}: {res.n_steps} steps, {seconds:.1f} s")
            print(res.table())
            runs.append({"loss": loss, "noise": noise, "seconds": seconds, **res.to_dict()})

    collinear = None
    if not quick:
        collinear = {f"noise_{noise:g}": _collinear_demo(mj, fit_parameters, truth_params,
                                                          noisy[noise], integrator, noise)
                     for noise in (0.0, max(noise_levels))}

    summary = _summary(runs, labels)
    out = {
        "config": {"quick": quick, "seed": seed, "n_samples": n_samples, "dt": 0.1,
                   "throttle_deg": [20.0, high_deg], "fuel_prbs_kg_s": FUEL_PRBS_KG_S,
                   "steps_per_second": integrator.steps_per_second,
                   "truth_spread": TRUTH_SPREAD, "start_offset": START_OFFSET,
                   "noise_levels": list(noise_levels), "losses": list(losses),
                   "window": 20, "names": labels},
        "truth": truth, "start": start, "runs": runs, "summary": summary,
        "collinear_demo": collinear,
    }
    json_path = mj.write_json(out_dir / "fit_params.json", out)
    fig_path = _figure(runs, labels, noise_levels, losses, out_dir / "fit_params.png")
    print(f"\nwrote {json_path} and {fig_path}")
    return out


def _params_with(mj, base, slots, values):
    import numpy as np

    fields = {}
    for s, v in zip(slots, values):
        if s.index is None:
            fields[s.name] = v
        else:
            arr = np.array(fields.get(s.name, np.asarray(getattr(base, s.name))), float)
            arr[s.index] = v
            fields[s.name] = arr
    return mj.replace_params(base, **fields)


def _collinear_demo(mj, fit_parameters, truth_params, traj, integrator, noise) -> dict:
    """H_u and eta_n[0] enter the indicated power almost only as a product (η_n =
    c0·(1 − c1·n^−c2) + offset): a nearly singular Hessian, correlation ≈ −1. Noise-free
    the pair is still found (the offset breaks the tie); with noise the two wander
    together along the valley and only the product is determined."""
    truth = {"H_u": float(truth_params.H_u), "eta_n[0]": float(truth_params.eta_n[0])}
    start = {"H_u": truth["H_u"] * 1.2, "eta_n[0]": truth["eta_n[0]"] * 0.8}
    res = fit_parameters(traj, ["H_u", "eta_n[0]"], start=start, truth=truth, loss="full",
                         params=truth_params, integrator=integrator)
    print(f"\ncollinear pair (H_u, eta_n[0]), full loss, noise {noise:g}:")
    print(res.table())
    product = float(res.estimate[0] * res.estimate[1] / (truth["H_u"] * truth["eta_n[0]"]))
    print(f"product H_u·eta_n[0] / truth − 1 = {product - 1:+.2e}; "
          f"correlation {res.correlation[0, 1]:+.5f}")
    return {**res.to_dict(), "product_rel_error": product - 1.0}


def _summary(runs, labels) -> dict:
    import numpy as np

    out = {}
    for r in runs:
        key = f"{r['loss']}@{r['noise']}"
        errs = {n: r["parameters"][n]["rel_error"] for n in labels}
        out[key] = {
            "max_abs_rel_error": float(np.max(np.abs([e for e in errs.values()]))),
            "condition_number": r["condition_number"], "success": r["success"],
        }
    # identifiability from the noise-free Hessian: predicted s.e. at noise 0.005
    clean = [r for r in runs if r["noise"] == 0.0]
    ident = {}
    for r in clean:
        ident[r["loss"]] = {n: bool(0.005 * r["parameters"][n]["rel_se_unit_noise"]
                                    < IDENTIFIABLE_SE) for n in labels}
    out["identifiable_at_noise_0.005"] = ident
    out["noise_free_within_2pct"] = {
        r["loss"]: all(abs(r["parameters"][n]["rel_error"]) < NOISE_FREE_TARGET
                       for n in labels) for r in clean}
    return out


def _figure(runs, labels, noise_levels, losses, path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    floor = 1e-6  # % : noise-free errors are rounding (~1e-12 %); drawn at this floor
    fig, axes = plt.subplots(2, 2, figsize=(13, 9))
    run = {(r["loss"], r["noise"]): r for r in runs}

    ax = axes[0, 0]
    x = np.arange(len(labels))
    width = 0.8 / (len(noise_levels) * len(losses))
    i = 0
    for loss in losses:
        for noise in noise_levels:
            r = run[loss, noise]
            err = np.array([abs(r["parameters"][n]["rel_error"]) for n in labels]) * 100
            pos = x - 0.4 + width * (i + 0.5)
            ax.bar(pos, np.maximum(err, floor), width, alpha=0.85,
                   hatch="//" if loss == "full" else None,
                   label=f"{loss.replace('_', ' ')}, noise {noise:g}")
            if noise > 0:
                se = np.array([r["parameters"][n]["rel_std_error"] or 0.0 for n in labels])
                ax.plot(pos, 200 * se, "k_", markersize=9)
            i += 1
    ax.axhline(100 * NOISE_FREE_TARGET, color="r", lw=0.8, ls="--", label="2 % target")
    ax.set_yscale("log")
    ax.set_ylim(floor / 2, 1e4)  # headroom for the legend
    ax.set_xticks(x, labels, rotation=30)
    ax.set_ylabel("|estimate/truth − 1| [%]")
    ax.set_title(f"Recovery from ±20 % starts (black: 2 × std error; noise-free at the "
                 f"{floor:g} % floor)", fontsize=9)
    ax.legend(fontsize=7, ncol=3, loc="upper left")

    ax = axes[0, 1]
    noisy = [n for n in noise_levels if n > 0]
    for k, name in enumerate(labels):
        color = f"C{k}"
        for loss, marker in zip(losses, ("o", "s")):
            err = [abs(run[loss, n]["parameters"][name]["rel_error"]) * 100 for n in noisy]
            ax.loglog(noisy, err, marker + ("-" if loss == losses[0] else ":"), color=color,
                      label=name if loss == losses[0] else None)
        clean = run[losses[0], 0.0] if (losses[0], 0.0) in run else run[losses[0], noisy[0]]
        unit = clean["parameters"][name]["rel_se_unit_noise"]
        ax.loglog(noisy, [100 * n * unit for n in noisy], "--", color=color, lw=0.8)
    ax.set_xlabel("relative sensor noise (std)")
    ax.set_ylabel("|error| [%]")
    ax.set_title("Degradation with noise (markers: " + ", ".join(
        f"{m} {loss.replace('_', ' ')}" for loss, m in zip(losses, ("o", "s")))
        + "; dashed: predicted 1σ)", fontsize=9)
    ax.legend(fontsize=7, ncol=2)

    ax = axes[1, 0]
    for loss in losses:
        r = run[loss, noise_levels[0]]
        eig = np.array(r["eigenvalues"], float)
        ax.semilogy(np.arange(1, eig.size + 1), eig, "o-",
                    label=f"{loss.replace('_', ' ')}: condition {r['condition_number']:.3g}")
    ax.set_xticks(np.arange(1, len(labels) + 1))
    ax.set_xlabel("eigenvalue index (ascending)")
    ax.set_ylabel("eigenvalue of J^T J (θ = log p/p_start)")
    ax.set_title(f"Gauss–Newton Hessian at the solution (noise {noise_levels[0]:g})",
                 fontsize=9)
    ax.legend(fontsize=8)

    ax = axes[1, 1]
    r = run[losses[0], noise_levels[0]]
    corr = np.array(r["correlation"], float)
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(labels)), labels, rotation=45)
    ax.set_yticks(range(len(labels)), labels)
    for a in range(len(labels)):
        for b in range(len(labels)):
            ax.text(b, a, f"{corr[a, b]:.2f}", ha="center", va="center", fontsize=7,
                    color="w" if abs(corr[a, b]) > 0.6 else "k")
    ax.set_title(f"correlation of the estimates ({losses[0].replace('_', ' ')})", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


# --------------------------------------------------------------------------- CLI



if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", default="results/fit")
    a = p.parse_args()
    main(quick=a.quick, seed=a.seed, out_dir=a.out_dir)
