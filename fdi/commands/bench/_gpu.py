"""`mvem-fdi bench --device gpu`: rollout throughput against batch size on one accelerator.

For a GPU (or any single JAX device): the sweep kernel with the default integrator
(`batched_exprk4`) and the RK4-40 reference (`rk4_40`), float32, at 1e3 … 1e6
scenarios, the whole batch as one block (`block_size` = batch: on a GPU the scenarios
are the parallel axis; the CPU's cache-sized blocks would serialise them). Each point
records lowering, compilation, the first run and the best of the repeats, so the curve
shows what a first call costs as well as the steady state. Outputs kept on the device
are the measured outputs and `ok`; when batch × samples would not fit in
`max_scenario_samples` the samples are cut (recorded per point: throughput is per
scenario-sample, so points stay comparable).

Writes FILE.json (the same top-level layout as the CPU bench: `rollout`, `machine`,
`versions`, plus `curve`) and FILE.md. Run on a GPU host with
`experiments/gpu_bench.sh` (no GPU was available when this was written: it was run on
the CPU with small batches only, `tests/test_bench.py`).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

GPU_BATCHES = (1_000, 10_000, 100_000, 1_000_000)
MAX_SCENARIO_SAMPLES = 2.5e8  # float32 y_meas of 2.5e8 scenario-samples: 4 GB


def curve(batches=GPU_BATCHES, samples: int = 2070, dtypes=("float32",), repeats: int = 3,
          seed: int = 0, max_scenario_samples: float = MAX_SCENARIO_SAMPLES) -> list[dict]:
    """One row per (implementation, dtype, batch) on `jax.devices()[0]`."""
    from . import _setup as bench

    jax = bench._jax_setup()
    import jax.numpy as jnp

    import mvem_jax as mj

    simulate_closed_loop_batch = mj.simulate_closed_loop_batch

    device = jax.devices()[0]
    rows = []
    for dtype_name in dtypes:
        dtype = jnp.dtype(dtype_name)
        P, C = bench._model(dtype)
        for impl, integrator in (("batched_exprk4", bench._integrator(None)),
                                 ("rk4_40", bench._rk4_40())):
            for b in batches:
                n = int(min(samples, max(1, max_scenario_samples // b)))
                th, off, faults = jax.device_put(bench._scenarios(b, n, seed, dtype), device)

                def fn(th, off, faults, integrator=integrator, b=b):
                    tr = simulate_closed_loop_batch(P, C, th, fuel_offset_kg_s=off,
                                                    faults=faults, dt=bench.DT,
                                                    integrator=integrator, block_size=b)
                    return tr.y_meas, tr.ok

                t0 = time.perf_counter()
                lower_s, compile_s, first_s, runs, out = bench._time(fn, (th, off, faults),
                                                                     repeats)
                best = min(runs)
                rows.append({
                    "implementation": impl, "batch": b, "samples": n, "dtype": dtype_name,
                    "devices": 1, "platform": device.platform,
                    "device_kind": getattr(device, "device_kind", str(device)),
                    "steps_per_sample": integrator.substeps(bench.DT),
                    "samples_per_s": b * n / best,
                    "samples_per_s_median": b * n / float(np.median(runs)),
                    "lower_s": lower_s, "compile_s": compile_s, "first_run_s": first_s,
                    "run_s": best, "repeats": len(runs),
                    "first_call_samples_per_s": b * n / (lower_s + compile_s + first_s),
                    "wall_s": time.perf_counter() - t0,
                    "ok_fraction": float(np.asarray(out[1]).mean()),
                })
                print(f"  {impl:16s} {dtype_name} B={b:8d} N={n}: "
                      f"{rows[-1]['samples_per_s']:.3e} samples/s, compile {compile_s:.1f} s",
                      flush=True)
                del out
    return rows


def main(out: str | Path, batches=GPU_BATCHES, samples: int = 2070, seed: int = 0,
         repeats: int = 3) -> dict:
    from . import _setup as bench

    jax = bench._jax_setup()
    t0 = time.perf_counter()
    rows = curve(batches, samples, repeats=repeats, seed=seed)
    res = {"rollout": rows, "curve": {
        impl: [{k: r[k] for k in ("batch", "samples", "samples_per_s", "compile_s",
                                  "lower_s", "first_run_s", "first_call_samples_per_s")}
               for r in rows if r["implementation"] == impl]
        for impl in sorted({r["implementation"] for r in rows})},
        "target": {"samples_per_s": 1e8, "at_batch_ge": 1e5, "card": "H100-class"},
        "machine": bench._machine(), "versions": bench._versions(),
        "config": {"mode": "device", "batches": list(batches), "samples": samples,
                   "seed": seed, "repeats": repeats, "backend": jax.default_backend()},
        "wall_s": time.perf_counter() - t0}
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=2))
    tmp.replace(path)
    lines = ["# mvem-fdi bench --device gpu", "",
             f"{res['machine']['jax_devices']}; jax {res['versions']['jax']}.", "",
             "| implementation | batch | samples | samples/s (best) | lower+compile s | "
             "first run s | first call samples/s |", "|---|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['implementation']} | {r['batch']} | {r['samples']} | "
              f"{r['samples_per_s']:.3g} | {r['lower_s'] + r['compile_s']:.1f} | "
              f"{r['first_run_s']:.2f} | {r['first_call_samples_per_s']:.3g} |" for r in rows]
    path.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print(f"wrote {path}, {path.with_suffix('.md')}")
    return res
