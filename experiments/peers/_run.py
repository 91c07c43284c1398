"""Runs against peers' code: SysIdentPy, the Fault Diagnosis Toolbox and python-control.

1. **SysIdentPy**: one FROLS NARX per output that sees the other outputs' past as
   exogenous inputs, run free jointly; its lags, degree and basis tuned on the
   validation seed our model was chosen on; tuned, at its defaults and with its own past
   only, against our RBF model on the test seed (`sysidentpy.tuned.mae`,
   `sysidentpy.default.mae`, `sysidentpy.ours_mae`; `experiments.peers._sysid`).
2. **Fault Diagnosis Toolbox**: the MVEM's equations as a structural model, checked
   against the JAX model's Jacobian structure, its isolability (`fdt.isolability`), the
   angle between every pair of our fault signatures (`fdt.angles_deg`,
   `fdt.min_angle_deg`) and the detector's measured confusion
   (`experiments.peers._isolability`).
3. **python-control**: the engine linearised, closed with the paper's PID and with
   `mvem_jax.tune_pid`'s PI; margins and a small throttle step against our own linear
   loop and the MVEM's nonlinear one (`control.paper`, `control.tuned`;
   `experiments.peers._control`).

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
import warnings
from pathlib import Path

import numpy as np

PACKAGES = {"sysidentpy": "sysidentpy", "fdt": "faultdiagnosistoolbox", "control": "control"}
OPERATING_POINTS_DEG = (25.0, 40.0, 55.0)


def _unavailable(module: str) -> str | None:
    try:
        importlib.import_module(module)
    except Exception as e:  # noqa: BLE001  (any import failure is reported, not raised)
        return f"cannot import {module!r}: {type(e).__name__}: {e}"
    return None


def _failed(e: Exception) -> dict:
    return {"status": "unavailable", "reason": f"{type(e).__name__}: {e}"}


def _sysid_part(tr, out, quick: bool, res: dict) -> dict:
    from . import _figures, _sysid

    roles = {"train": "train", "val": "val", "test": "test_model"}
    data = {k: (tr.U[tr.index[r]], tr.Y_true[tr.index[r]]) for k, r in roles.items()}
    seeds = {k: tr.seeds[r] for k, r in roles.items()}
    with warnings.catch_warnings():  # FROLS warns when the term budget exceeds the space
        warnings.simplefilter("ignore", UserWarning)
        r = _sysid.compare(tr.model, data, quick=quick, seeds=seeds)
    preds = r.pop("predictions")
    r["ours_selection"] = tr.selection
    r["data"] = {"train": f"reproduce 'train' (seed {seeds['train']}, noise-free outputs, "
                          "as reproduce's model)",
                 "validation": f"reproduce 'val' (seed {seeds['val']}): our lags and width "
                               "and SysIdentPy's grid were chosen here",
                 "test": f"reproduce 'test_model' (seed {seeds['test']}, noise-free; no "
                         "selection step used it)",
                 "n_samples": int(tr.U.shape[1])}
    res["figures"]["sysidentpy"] = _figures.sysid(
        out, data["test"][1], preds,
        {"ours": "ours (RBF, 15 units)", "sysidentpy": "SysIdentPy tuned"})
    return r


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

    from . import _figures
    from ._train import train

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = print if verbose else (lambda *a, **k: None)
    t0 = time.perf_counter()
    n_test = 1 if quick else 3
    res: dict = {"quick": bool(quick), "seed": int(seed), "figures": {}, "timings_s": {}}
    res["versions"] = {k: _version(m) for k, m in PACKAGES.items()}

    t = time.perf_counter()
    tr = train(quick, seed, n_test)
    res["timings_s"]["train"] = time.perf_counter() - t
    say(f"trained the reproduce pipeline ({res['timings_s']['train']:.1f} s)")
    tuned_gains = None

    why = _unavailable("sysidentpy")
    t = time.perf_counter()
    try:
        res["sysidentpy"] = ({"status": "unavailable", "reason": why} if why
                             else _sysid_part(tr, out, quick, res))
    except Exception as e:  # noqa: BLE001
        res["sysidentpy"] = _failed(e)
    res["timings_s"]["sysidentpy"] = time.perf_counter() - t
    s = res["sysidentpy"]
    say(f"sysidentpy tuned {s.get('tuned', {}).get('mae')}, default "
        f"{s.get('default', {}).get('mae')} vs ours {s.get('ours_mae')}")

    why = _unavailable("faultdiagnosistoolbox")
    t = time.perf_counter()
    try:
        if why:
            res["fdt"] = {"status": "unavailable", "reason": why}
        else:
            from . import _fdt, _isolability

            tuned_gains, _ = mj.tune_pid(tr.params, tr.table)
            res["fdt"], mats = _isolability.run(tr, n_test, OPERATING_POINTS_DEG,
                                                tuned_gains=tuned_gains)
            res["figures"]["isolability"] = _figures.isolability(
                out, mats, res["fdt"]["angles_deg"], _fdt.FAULTS)
    except Exception as e:  # noqa: BLE001
        res["fdt"] = _failed(e)
    res["timings_s"]["fdt"] = time.perf_counter() - t
    say(f"fdt: min signature angle {res['fdt'].get('min_angle_deg')} deg "
        f"{res['fdt'].get('min_angle_pair')}, hand structure matches the Jacobian "
        f"{res['fdt'].get('structure_check', {}).get('hand_matches_jacobian')}")

    why = _unavailable("control")
    t = time.perf_counter()
    try:
        if why:
            res["control"] = {"status": "unavailable", "reason": why}
        else:
            from . import _control

            r = _control.compare_controllers(n=100 if quick else 300)
            res["figures"]["control"] = _figures.control(
                out, {k: v.pop("traces") for k, v in r.items()})
            res["control"] = {"status": "ok", **r}
    except Exception as e:  # noqa: BLE001
        res["control"] = _failed(e)
    res["timings_s"]["control"] = time.perf_counter() - t
    for k in ("paper", "tuned"):
        c = res["control"].get(k, {})
        say(f"control {k}: crossover {c.get('crossover_rad_s')} rad/s, phase margin "
            f"{c.get('phase_margin_deg')} deg, gain margin {c.get('gain_margin_db')} dB, "
            f"max_rel_diff {c.get('max_rel_diff')}")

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
    ap.add_argument("--quick", action="store_true", help="smaller sizes (a few minutes)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    main(quick=a.quick, seed=a.seed, out_dir=a.out)
