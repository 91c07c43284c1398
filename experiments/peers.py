"""Runs against peers' code: SysIdentPy, the Fault Diagnosis Toolbox and python-control.

1. **SysIdentPy**: a polynomial NARX per output (FROLS, the same lags) on the training
   data of the `reproduce` pipeline's 15-unit RBF model, both run free on its noise-free
   held-out seed; MAE scaled by the training range (eq. 14): `sysidentpy.mae`,
   `sysidentpy.ours_mae` (`experiments._peers_sysid`).
2. **Fault Diagnosis Toolbox**: the MVEM's equations as a structural model, its
   structural isolability matrix (`fdt.isolability`), against the isolability read off
   our autodiff steady-state fault signatures and off the detector's measured confusion
   matrix on the Table 4 sequence(s), disagreements listed with a reason
   (`experiments._peers_fdt`).
3. **python-control**: the engine linearised by `mvem_jax.linearize`, discretised at the
   ECU rate and closed with the paper's PID; a small throttle step against the MVEM's own
   closed loop (`control.max_rel_diff`), and the loop's margins
   (`experiments._peers_control`).

A package that is missing or fails gets `{"status": "unavailable", "reason": ...}` in
`peers.json` instead of numbers; the other parts still run. Install all three with
`pip install -e ".[peers]"`.

Run: `python -m experiments.peers [--quick] [--seed N] --out DIR` (writes
`DIR/peers.json` and `DIR/*.png`).
"""

from __future__ import annotations

import argparse
import importlib
import time
from pathlib import Path

import numpy as np

PACKAGES = {"sysidentpy": "sysidentpy", "fdt": "faultdiagnosistoolbox", "control": "control"}


def _unavailable(module: str) -> str | None:
    try:
        importlib.import_module(module)
    except Exception as e:  # noqa: BLE001  (any import failure is reported, not raised)
        return f"cannot import {module!r}: {type(e).__name__}: {e}"
    return None


def _failed(e: Exception) -> dict:
    return {"status": "unavailable", "reason": f"{type(e).__name__}: {e}"}


def _save(fig, path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path.name)


def _fig_sysid(out, y, preds, n_plot=500):
    import matplotlib.pyplot as plt

    from ._peers_sysid import OUTPUTS

    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    k = np.arange(min(n_plot, y.shape[0]))
    for j, ax in enumerate(axes):
        ax.plot(k, y[k, j], "k", lw=1, label="MVEM (test seed)")
        ax.plot(k, preds["ours"][k, j], lw=1, label="ours (RBF, 15 units)")
        ax.plot(k, preds["sysidentpy"][k, j], lw=1, ls="--", label="SysIdentPy (FROLS)")
        ax.set_ylabel(OUTPUTS[j])
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("sample")
    return _save(fig, out / "sysidentpy_free_run.png")


def _fig_control(out, tr):
    import matplotlib.pyplot as plt

    from ._peers_control import OUTPUTS

    fig, axes = plt.subplots(4, 1, figsize=(7, 8), sharex=True)
    for j, ax in enumerate(axes):
        ax.plot(tr["t_s"], tr["mvem"][:, j], "k", lw=1.5, label="MVEM closed loop")
        ax.plot(tr["t_s"], tr["linear"][:, j], "--", lw=1, label="python-control (linear)")
        ax.set_ylabel("δ" + OUTPUTS[j])
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, out / "control_step.png")


def _fig_isolability(out, mats: dict):
    import matplotlib.pyplot as plt

    from ._peers_fdt import FAULTS

    fig, axes = plt.subplots(1, len(mats), figsize=(4 * len(mats), 4))
    for ax, (name, m) in zip(np.atleast_1d(axes), mats.items()):
        ax.imshow(np.asarray(m), cmap="Greys", vmin=0, vmax=1)
        ax.set_xticks(range(6), [f[:6] for f in FAULTS], rotation=60, fontsize=7)
        ax.set_yticks(range(6), [f[:6] for f in FAULTS], fontsize=7)
        ax.set_title(f"{name}\n(black: not isolable)", fontsize=9)
    return _save(fig, out / "isolability.png")


def _train(quick: bool, seed: int, n_test: int):
    import fdi

    cfg = fdi.TrainConfig.quick() if quick else fdi.TrainConfig()
    return cfg, fdi.train_detector(cfg, seed, n_test=n_test)


def _confusion(tr, cfg, n_test: int) -> np.ndarray:
    """Pooled confusion counts over the Table 4 sequences, rows true fault, columns the
    decided fault (the six faults only; 'no fault' decisions are not isolation)."""
    import jax
    import jax.numpy as jnp

    import fdi

    idx = jnp.array([tr.role[f"test:{j}"] for j in range(n_test)])
    diag = jax.jit(jax.vmap(lambda u, y: fdi.diagnose(tr.detector, u, y)))(tr.U[idx], tr.Y[idx])
    counts = sum(np.asarray(fdi.confusion_counts(np.asarray(diag.decision[j]),
                                                 tr.labels[int(i)], warmup=cfg.warmup,
                                                 grace=cfg.grace))
                 for j, i in enumerate(np.asarray(idx)))
    return np.asarray(counts).T[1:, 1:]


def _fdt_part(tr, cfg, n_test: int, angles) -> tuple[dict, dict]:
    import fdi

    from . import _peers_fdt as pf

    im_fdt, model = pf.structural_isolability()
    S = np.asarray(fdi.signature_matrix_steady(tr.params, np.asarray(angles, float),
                                               table=tr.table))
    im_sig, cos = pf.signature_isolability(np.concatenate(list(S), axis=0))
    # what the detector sees: d(raw residual of the trained model)/d(fault) along a
    # closed-loop run at 40 deg, averaged after the onset (jacfwd through the rollout)
    sig_t = fdi.signature_matrix_trajectory(tr.params, tr.controller, np.full(150, 40.0),
                                            onset_s=5.0, detector=tr.detector,
                                            residual="raw")
    R = np.asarray(sig_t.residuals)
    im_res, cos_res = pf.signature_isolability(R)
    counts = _confusion(tr, cfg, n_test)
    im_conf, conf = pf.confusion_isolability(counts)
    mats = {"structural (FDT)": im_fdt, "autodiff signatures": im_sig,
            "residual signatures": im_res, "measured confusion": im_conf}
    dis = {}
    for a, b, ka, kb in (("structural", "signatures", im_fdt, im_sig),
                         ("structural", "confusion", im_fdt, im_conf),
                         ("structural", "residual_signatures", im_fdt, im_res),
                         ("signatures", "confusion", im_sig, im_conf)):
        lst = pf.disagreements(ka, kb, a, b)
        for d in lst:
            d["reason"] = pf.explain(d, cos_res if b == "residual_signatures" else cos, conf)
        dis[f"{a}_vs_{b}"] = lst
    res = {
        "status": "ok",
        "convention": "im[i][j] = 1: fault i (row) can NOT be isolated from fault j "
                      "(column); identity = every fault isolable (FDT IsolabilityAnalysis)",
        "faults": list(pf.FAULTS),
        "model": {"unknowns": model.x, "knowns": model.z, "faults": model.f,
                  "equations": [e for e, _ in pf.EQUATIONS]
                  + [f"d{s} = d/dt {s}" for s in pf._STATES],
                  "redundancy": int(model.Redundancy()), "n_mso": len(model.MSO())},
        "isolability": im_fdt,
        "signatures": {"operating_points_deg": list(map(float, angles)),
                       "matrix": S, "isolability": im_sig, "abs_cos": np.abs(cos),
                       "rule": "not isolable when |cos| of the stacked signature columns "
                               "> 0.99 or a column is zero"},
        "residual_signatures": {"throttle_deg": 40.0, "n_samples": 150, "onset_s": 5.0,
                                "matrix": R, "isolability": im_res,
                                "abs_cos": np.abs(cos_res),
                                "rule": "as for the signatures, on the detector's raw "
                                        "residual Jacobian (fdi.signature_matrix_trajectory)"},
        "confusion": {"n_sequences": n_test, "counts_true_by_decided": counts,
                      "row_share": conf, "isolability": im_conf,
                      "rule": "not isolable when >= 10 % of a fault's decided samples "
                              "go to the other fault"},
        "agrees_with_signatures": bool(np.array_equal(im_fdt, im_sig)
                                       and np.array_equal(im_fdt, im_res)),
        "agrees_with_confusion": bool(np.array_equal(im_fdt, im_conf)),
        "disagreements": dis,
        "closest_pairs": _closest_pairs(cos, conf),
    }
    return res, mats


def _closest_pairs(cos, conf, k: int = 3) -> list[dict]:
    """The fault pairs nearest to being confused, by signature collinearity, with the
    measured confusion share beside (the margin by which the three matrices agree)."""
    from ._peers_fdt import FAULTS

    c = np.abs(np.asarray(cos, float))
    pairs = sorted(((c[i, j], i, j) for i in range(6) for j in range(i + 1, 6)), reverse=True)
    return [{"faults": [FAULTS[i], FAULTS[j]], "signature_abs_cos": float(v),
             "signature_angle_deg": float(np.degrees(np.arccos(min(v, 1.0)))),
             "confusion_share": [float(conf[i, j]), float(conf[j, i])],
             "note": "both move mainly the AFR (and the speed); the rule calls them "
                     "isolable while |cos| < 0.99, the classifier separates them by the "
                     "pressure/temperature rows and the transient shape"}
            for v, i, j in pairs[:k]]


def main(*, quick: bool = False, seed: int = 0, out_dir="results/peers",
         verbose: bool = True) -> dict:
    """Run the three comparisons; write `peers.json` and the figures into `out_dir`.

    **Returns:** the dict written to `peers.json`.
    """
    from fdi.commands._runtime import configure

    configure()
    import matplotlib

    matplotlib.use("Agg")
    import mvem_jax as mj

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.perf_counter()
    n_test = 1 if quick else 3
    res: dict = {"quick": bool(quick), "seed": int(seed), "figures": {}, "timings_s": {}}
    res["versions"] = {k: _version(m) for k, m in PACKAGES.items()}

    t = time.perf_counter()
    cfg, tr = _train(quick, seed, n_test)
    res["timings_s"]["train"] = time.perf_counter() - t
    say(f"trained the reproduce pipeline ({res['timings_s']['train']:.1f} s)")

    # 1. SysIdentPy
    why = _unavailable("sysidentpy")
    if why:
        res["sysidentpy"] = {"status": "unavailable", "reason": why}
    else:
        from . import _peers_sysid

        t = time.perf_counter()
        # the data of reproduce's Table 5: noise-free training seed, the test seed that no
        # selection step used (noise-free outputs)
        i_tr, i_te = tr.role["train"], tr.role["test_model"]
        U, Y = np.asarray(tr.U), np.asarray(tr.trajs.y_true)
        try:
            r = _peers_sysid.compare(tr.model, U[i_tr], Y[i_tr], U[i_te], Y[i_te],
                                     n_info_values=10 if quick else 15)
            preds = r.pop("predictions")
            # the same with SysIdentPy's recursive least squares estimator (lambda = 1)
            r_rls = _peers_sysid.compare(tr.model, U[i_tr], Y[i_tr], U[i_te], Y[i_te],
                                         n_info_values=10 if quick else 15,
                                         estimator="rls")
            r["rls_estimator"] = {"mae": r_rls["mae"], "ours_better_on": r_rls["ours_better_on"]}
            r["data"] = {"train": f"reproduce 'train' (seed {tr.plan[i_tr][1]}, noise-free "
                                  "outputs, as reproduce's model)",
                         "test": f"reproduce 'test_model' (seed {tr.plan[i_te][1]}, "
                                 "noise-free; no selection step used it)",
                         "n_samples": int(U.shape[1])}
            res["figures"]["sysidentpy"] = _fig_sysid(out, Y[i_te], preds)
            res["sysidentpy"] = r
        except Exception as e:  # noqa: BLE001
            res["sysidentpy"] = _failed(e)
        res["timings_s"]["sysidentpy"] = time.perf_counter() - t
        say(f"sysidentpy: {res['sysidentpy'].get('mae')} vs ours "
            f"{res['sysidentpy'].get('ours_mae')}")

    # 2. Fault Diagnosis Toolbox
    why = _unavailable("faultdiagnosistoolbox")
    if why:
        res["fdt"] = {"status": "unavailable", "reason": why}
    else:
        t = time.perf_counter()
        try:
            res["fdt"], mats = _fdt_part(tr, cfg, n_test, (25.0, 40.0, 55.0))
            res["figures"]["isolability"] = _fig_isolability(out, mats)
        except Exception as e:  # noqa: BLE001
            res["fdt"] = _failed(e)
        res["timings_s"]["fdt"] = time.perf_counter() - t
        say(f"fdt: agrees with signatures {res['fdt'].get('agrees_with_signatures')}, "
            f"with confusion {res['fdt'].get('agrees_with_confusion')}")

    # 3. python-control
    why = _unavailable("control")
    if why:
        res["control"] = {"status": "unavailable", "reason": why}
    else:
        from . import _peers_control

        t = time.perf_counter()
        try:
            r = _peers_control.compare(n=100 if quick else 300)
            res["figures"]["control"] = _fig_control(out, r.pop("traces"))
            res["control"] = r
        except Exception as e:  # noqa: BLE001
            res["control"] = _failed(e)
        res["timings_s"]["control"] = time.perf_counter() - t
        say(f"control: max_rel_diff {res['control'].get('max_rel_diff')}")

    res["timings_s"]["total"] = time.perf_counter() - t0
    mj.write_json(out / "peers.json", _jsonable(res))
    say(f"wrote {out / 'peers.json'} ({res['timings_s']['total']:.1f} s)")
    return res


def _version(module: str):
    try:
        from importlib.metadata import version

        return version(module)
    except Exception:  # noqa: BLE001
        return None


def _jsonable(x):
    """Arrays to lists, non-finite floats to None (peers.json is strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def cli(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="results/peers", help="output folder")
    ap.add_argument("--quick", action="store_true", help="smaller sizes (about a minute)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    main(quick=a.quick, seed=a.seed, out_dir=a.out)


if __name__ == "__main__":
    cli()
