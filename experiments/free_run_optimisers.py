"""Optimisers for the 15-unit independent model through its free run, compared on the
`development` seeds of the seed registry (none of them used by any reported figure):
the RLS start, Levenberg–Marquardt (`fdi.fit_free_run`) with and without geodesic
acceleration, growing horizons, the Charbonnier (≈ MAE) loss and output weights.

    python -m experiments.free_run_optimisers [--quick] [--out results/free_run_optimisers]

Writes `free_run_optimisers.json`: per row the free-run MAE (scaled, eq. 14) on the
training, validation and test records (mean and worst over the test records), and the
fit's wall and process CPU time (compile included).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

OUTPUTS = ("speed", "pressure", "temperature", "afr")
ROWS = {  # name: fdi.fit_free_run keywords
    "lm_plain_70": dict(horizons=(None,), iterations=(70,), acceleration=False),
    "lm_growing_70": dict(horizons=(20, 100, 400, None), iterations=(5, 10, 20, 35),
                          acceleration=False),
    "lm_accel_30": dict(horizons=(None,), iterations=(30,)),
    "lm_accel_50": dict(horizons=(None,), iterations=(50,)),
    "lm_accel_80": dict(horizons=(None,), iterations=(80,)),
    "lm_accel_80_charbonnier": dict(horizons=(None,), iterations=(80,), l1_scale=1e-3),
    "lm_accel_80_temperature_x2": dict(horizons=(None,), iterations=(80,),
                                       output_weights=(1.0, 1.0, 2.0, 1.0)),
    "lm_accel_50_no_centres": dict(horizons=(None,), iterations=(50,),
                                   train=("weights", "bias", "linear", "widths")),
}
QUICK = ("lm_accel_30",)


def main(*, quick: bool = False, out_dir="results/free_run_optimisers", n_test: int = 5,
         verbose: bool = True) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import fdi
    import mvem_jax as mj

    say = print if verbose else (lambda *a, **k: None)
    sr = fdi.seed_roles(0, "development")
    seeds = [sr["model_training"][0], sr["model_selection"][0], *sr["model_test"][:n_test]]
    P = mj.EngineParams()
    ctrl = mj.Controller(mj.calibrate_feedforward(P), mj.PAPER_GAINS)
    batch = fdi.make_batch(seeds, [mj.no_faults()] * len(seeds), 5e-5, 0.002)
    tr = fdi.run_scenarios_batched(P, ctrl, batch, n_samples=2070, dt=0.1, noise=0.002)
    U, Y = np.asarray(fdi.inputs_of(tr)), np.asarray(tr.y_true)  # noise-free, as reproduce

    def mae(m, i):
        p = np.asarray(fdi.predict_independent(m, U[i], Y[i]))
        lo, hi = np.asarray(m.y_scaler.lo), np.asarray(m.y_scaler.hi)
        return (np.abs(p - Y[i])[m.max_lag:] / (hi - lo)).mean(0)

    def row(m, extra):
        te = np.array([mae(m, i) for i in range(2, 2 + n_test)])
        r = {"train": dict(zip(OUTPUTS, mae(m, 0).tolist())),
             "validation": dict(zip(OUTPUTS, mae(m, 1).tolist())),
             "test_mean": dict(zip(OUTPUTS, te.mean(0).tolist())),
             "test_worst": dict(zip(OUTPUTS, te.max(0).tolist())), **extra}
        say(f"{extra['name']:28s} " + " ".join(f"{o} {r['test_mean'][o]:.4f}" for o in OUTPUTS)
            + f"  ({extra.get('cpu_s', 0):.1f} s CPU)")
        return r

    spec = fdi.RegressorSpec((1, 2), (1, 2))
    start = fdi.fit_narx_rls(U[0], Y[0], 15, spec, key=jax.random.key(sr["keys"][0]),
                             mu=1.0, width_scale=3.0, n_init=4, linear=True)
    rows = [row(start, {"name": "rls_start"})]
    for name in (QUICK if quick else ROWS):
        kw = ROWS[name]
        t, c = time.perf_counter(), time.process_time()
        m, rec = fdi.fit_free_run(start, U[0], Y[0], validation=(U[1], Y[1]), **kw)
        jax.block_until_ready(m.net.weights)
        rows.append(row(m, {"name": name, "wall_s": time.perf_counter() - t,
                            "cpu_s": time.process_time() - c,
                            "best_iteration": int(rec.best_iteration),
                            "accepted": int(np.asarray(rec.accepted).sum()),
                            "settings": {k: list(v) if isinstance(v, tuple) else v
                                         for k, v in kw.items()}}))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = {"seeds": {"train": seeds[0], "validation": seeds[1], "test": seeds[2:]},
           "start": "fdi.fit_narx_rls, input lags 1-2, output lags 1-2, 15 units, width x3, "
                    "linear tail, mu = 1", "rows": rows}
    (out / "free_run_optimisers.json").write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="results/free_run_optimisers")
    a = ap.parse_args()
    main(quick=a.quick, out_dir=a.out)
