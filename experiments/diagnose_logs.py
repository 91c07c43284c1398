"""Diagnose logs of engines that are not the detector's model, each begun by a fault-free
commissioning stretch, and score `fdi.diagnose_log` on them.

The engines: fleet members several percent off the nominal parameters (`sample_fleet`,
fuel-film parameters dispersed more), the isothermal or the adiabatic manifold, a slower
EGO sensor (a larger `tau_ego` and an extra AFR sensor lag) and AR(1) coloured sensor
noise added to the measured outputs, all under the nominal ECU. One log per fault and
magnitude per engine: `commission` s fault-free, the fault from an onset near 100 s for
20 s, fault-free again to the end.

    PYTHONPATH=. python -m experiments.diagnose_logs --detector DIR [--engines 4]
        [--out results/diagnose_logs.json]

Scores per adaptation variant: alarms in the fault-free part (after commissioning, before
the onset, and from 5 s after the fault's end), detection delay from the onset (first
alarm sample at or after it, within the window + 5 s), and whether the event holding that
alarm names the fault.
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import fdi
import mvem_jax as mj

N, DT, COMMISSION, DURATION, GRACE = 1500, 0.1, 60.0, 20.0, 5.0
DISPERSION = {"V_i": 0.05, "m_at1": 0.03, "s_i": 0.03, "y_i": 0.03, "I_ac": 0.05,
              "k_b": 0.03, "eta_p": 0.02, "x_film": 0.15, "tau_f": 0.2}
VARIANTS = {
    "online, forgetting 0.999, hold-off 5 s": fdi.Adaptation(forgetting=0.999, hold_off=50),
    "online, forgetting 1, hold-off 5 s": fdi.Adaptation(forgetting=1.0, hold_off=50),
    "online, forgetting 0.999, hold-off 15 s": fdi.Adaptation(forgetting=0.999, hold_off=150),
}


def engines(n_engines: int, seed: int = 7):
    """(name, params, options, sensors) of each engine variant."""
    fleet = mj.sample_fleet(jax.random.key(seed), n_engines, DISPERSION)
    out = []
    for i in range(n_engines):
        p = jax.tree.map(lambda a, i=i: a[i], fleet)
        slow_ego = 3.0 if i % 2 else 2.0
        p = eqx.tree_at(lambda q: q.tau_ego, p, p.tau_ego * slow_ego)
        opts = mj.ModelOptions(pressure_form="adiabatic" if i % 2 else "isothermal")
        sens = mj.SensorOptions(lag_s=(0.0, 0.0, 0.0, 0.1 + 0.1 * (i % 2)))
        out.append((f"engine {i} ({opts.pressure_form}, tau_ego x{slow_ego:g}, AFR lag "
                    f"{0.1 + 0.1 * (i % 2):g} s)", p, opts, sens))
    return out


def ar1_noise(rng, n, sigma=0.002, phi=0.8):
    e = np.empty((n, 4))
    x = rng.standard_normal(4) * sigma
    for k in range(n):
        x = phi * x + np.sqrt(1 - phi**2) * sigma * rng.standard_normal(4)
        e[k] = x
    return e


def make_logs(n_engines: int, seed: int = 7):
    """Every log as (engine, fault, factor, onset_s, columns)."""
    ctrl = mj.Controller(mj.calibrate_feedforward(mj.EngineParams()), mj.paper_gains())
    rng = np.random.default_rng(seed)
    scen = [(f, k) for k in (1.0, 0.5) for f in mj.FAULT_NAMES]
    logs = []
    for name, p, opts, sens in engines(n_engines, seed):
        thr = np.stack([np.asarray(mj.make_schedule("ras", jax.random.key(1000 + 97 * len(logs)
                                                                          + j), N).throttle_deg)
                        for j in range(len(scen))])
        onsets = 100.0 + rng.uniform(-5, 5, len(scen))
        faults = [mj.make_faults({f: (mj.PAPER_MAGNITUDES[f] * k, o, o + DURATION)})
                  for (f, k), o in zip(scen, onsets)]
        fs = jax.tree.map(lambda *a: jnp.stack(a), *faults)
        sim = eqx.filter_jit(jax.vmap(lambda t, f, p=p, o=opts, s=sens: mj.simulate_closed_loop(
            p, ctrl, t, faults=f, options=o, sensors=s, dt=DT)))
        tr = sim(jnp.asarray(thr), fs)
        assert bool(np.all(np.asarray(tr.ok))), name
        for j, ((f, k), o) in enumerate(zip(scen, onsets)):
            y = np.asarray(tr.y_meas[j]) * (1.0 + ar1_noise(rng, N))
            cols = {"time_s": np.asarray(tr.time_s[j]),
                    "throttle_deg": np.asarray(tr.throttle_deg[j]),
                    "fuel_kg_s": np.asarray(tr.fuel_kg_s[j])}
            cols.update({c: y[:, i] for i, c in enumerate(fdi.LOG_COLUMNS[3:])})
            logs.append((name, f, k, float(o), cols))
    return logs


def score(diag: fdi.LogDiagnosis, fault: str, onset_s: float) -> dict:
    t = diag.time_s
    k_c = diag.commission_samples
    k_on = int(np.searchsorted(t, onset_s))
    k_end = int(np.searchsorted(t, onset_s + DURATION))
    k_g = int(np.searchsorted(t, onset_s + DURATION + GRACE))
    ff = np.zeros(t.shape[0], bool)
    ff[k_c:k_on] = True
    ff[k_g:] = True
    false_alarm = bool(np.any(diag.alarm & ff))
    hits = np.flatnonzero(diag.alarm[k_on:k_g])
    delay = named = None
    if hits.size:
        k = k_on + int(hits[0])
        delay = float(t[k] - onset_s)
        ev = [e for e in diag.events if e.start <= k < e.stop]
        named = bool(ev and ev[0].fault == fault)
    del k_end
    return {"false_alarm": false_alarm, "delay_s": delay, "named": named}


def main(argv=None):
    jax.config.update("jax_enable_x64", True)
    ap = argparse.ArgumentParser()
    ap.add_argument("--detector", required=True)
    ap.add_argument("--engines", type=int, default=4)
    ap.add_argument("--out", default="results/diagnose_logs.json")
    a = ap.parse_args(argv)
    det, meta = fdi.load_detector(a.detector)
    t0 = time.perf_counter()
    cache = Path(a.out).with_suffix(".logs.pkl")
    if cache.exists():
        logs = pickle.loads(cache.read_bytes())
    else:
        logs = make_logs(a.engines)
        cache.write_bytes(pickle.dumps(logs))
    print(f"{len(logs)} logs in {time.perf_counter() - t0:.0f} s", flush=True)
    res = {}
    runs = {"nominal (no commissioning)": None, **VARIANTS}
    for vname, ad in runs.items():
        rows = []
        for eng, f, k, o, cols in logs:
            d = (fdi.diagnose_log(det, cols, dt=DT) if ad is None else
                 fdi.diagnose_log(det, cols, dt=DT, commission_s=COMMISSION, adaptation=ad))
            rows.append(dict(score(d, f, o), engine=eng, fault=f, factor=k))
        summ = {}
        for k in (1.0, 0.5):
            r = [x for x in rows if x["factor"] == k]
            summ[f"x{k:g}"] = {
                "logs_with_false_alarm": sum(x["false_alarm"] for x in r),
                "detected_within_2s": sum(x["delay_s"] is not None and x["delay_s"] <= 2.0
                                          for x in r),
                "detected_within_5s": sum(x["delay_s"] is not None and x["delay_s"] <= 5.0
                                          for x in r),
                "named": sum(bool(x["named"]) for x in r), "n_logs": len(r),
                "faults_all_detected_2s": sorted({x["fault"] for x in r} - {
                    x["fault"] for x in r if x["delay_s"] is None or x["delay_s"] > 2.0}),
                "faults_named_everywhere": sorted({x["fault"] for x in r} - {
                    x["fault"] for x in r if not x["named"]}),
                "worst_delay_s": max((x["delay_s"] for x in r if x["delay_s"] is not None),
                                     default=None)}
        res[vname] = {"summary": summ, "logs": rows}
        print(vname, json.dumps(summ, indent=1), flush=True)
    out = {"n_logs": len(logs), "engines": [e[0] for e in engines(a.engines)],
           "dispersion": DISPERSION, "noise": "AR(1), phi 0.8, relative std 0.002",
           "detector_meta": meta, "results": res,
           "wall_s": time.perf_counter() - t0}
    mj.write_json(mj.output_dir(Path(a.out).parent) / Path(a.out).name, out)


if __name__ == "__main__":
    main()
