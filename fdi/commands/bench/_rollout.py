"""The rollout rows of `mvem-fdi bench`: every implementation timed on the same
scenarios, each with its accuracy on the timed scenarios; the multi-device rows in a
fresh process (`python -m fdi.commands.bench._rollout --_worker CFG`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from ._accuracy import accuracy_on_timed
from ._setup import (
    DIFFRAX_TOL,
    DT,
    _integrator,
    _jax_setup,
    _model,
    _peak_memory,
    _rk4_40,
    _scenarios,
    _time,
)

# --------------------------------------------------------------------------- rollout


def _implementations(vmap_batches, diffrax_batches, steps_per_second, rk4_min_steps=None):
    """(name, kind, integrator, batches or None for all) of every rollout row."""
    import mvem_jax as mj

    fast = _integrator(steps_per_second)
    rt, at = DIFFRAX_TOL
    rk4_min = [] if rk4_min_steps is None else [
        ("rk4_min", "batched", mj.Integrator(method="rk4", steps_per_second=int(round(
            rk4_min_steps / DT))), None)]
    return [("batched_exprk4", "batched", fast, None),
            *rk4_min,
            ("rk4_40", "batched", _rk4_40(), None),
            ("vmap_simulate_closed_loop", "vmap", fast, tuple(vmap_batches)),
            (f"diffrax_tsit5_pid_rtol{rt:g}", "vmap",
             mj.Integrator(method="accurate", rtol=rt, atol=at), tuple(diffrax_batches))]


def rollout_rows(batches, dtypes, n_samples, repeats, devices: int, seed: int,
                 vmap_batches=(), steps_per_second: int | None = None,
                 diffrax_batches=(), references=None, rk4_min_steps=None) -> list[dict]:
    """Throughput rows on `devices` local devices (must exist in this process).
    `references`: {batch: .npz path from `reference_states`} for `accuracy_on_timed`;
    `rk4_min_steps`: the `rk4_min` row's RK4 steps per sample (`find_rk4_min`), or None
    (no such row)."""
    jax = _jax_setup()
    import jax.numpy as jnp

    import mvem_jax as mj

    simulate_closed_loop_batch = mj.simulate_closed_loop_batch

    if jax.device_count() < devices:
        raise RuntimeError(f"{devices} devices requested, {jax.device_count()} present")
    references = references or {}
    mesh = None
    if devices > 1:
        mesh = jax.make_mesh((devices,), ("batch",),
                             axis_types=(jax.sharding.AxisType.Auto,),
                             devices=jax.devices()[:devices])
    rows = []
    for dtype_name in dtypes:
        dtype = jnp.dtype(dtype_name)
        P, C = _model(dtype)
        for impl, kind, integrator, only in _implementations(vmap_batches, diffrax_batches,
                                                             steps_per_second, rk4_min_steps):
            for b in (batches if only is None else only):
                th, off, faults = _scenarios(b, n_samples, seed, dtype)
                if kind == "batched":
                    def fn(th, off, faults, integrator=integrator):
                        tr = simulate_closed_loop_batch(P, C, th, fuel_offset_kg_s=off,
                                                        faults=faults, dt=DT, mesh=mesh,
                                                        integrator=integrator)
                        return tr.y_meas, tr.y_true, tr.fuel_kg_s, tr.afr_instant, tr.ok
                    args = (th, off, faults)
                else:
                    def one(th, off, faults, integrator=integrator):
                        tr = mj.simulate_closed_loop(P, C, th, fuel_offset_kg_s=off,
                                                     faults=faults, dt=DT,
                                                     integrator=integrator)
                        return tr.y_meas, tr.y_true, tr.fuel_kg_s, tr.afr_instant, tr.ok
                    fn = jax.vmap(one)
                    args = (th, off, faults)
                    if mesh is not None:  # plain jit sharding (docs/performance.md)
                        if b % devices:
                            continue
                        sh = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(
                            "batch"))
                        args = jax.device_put(args, sh)
                reps = repeats if b * n_samples <= 1024 * 2070 else max(3, repeats - 2)
                if impl.startswith("diffrax"):
                    reps = 1  # minutes per run at batch 1024 (the first run is timed too)
                cpu = []
                lower_s, compile_s, first_s, runs, out = _time(fn, args, reps, cpu)
                best, med = min(runs), float(np.median(runs))
                ok = np.asarray(out[4])
                fixed = integrator.method != "accurate"
                n_sub = integrator.substeps(DT) if fixed else None
                rows.append({
                    "implementation": impl, "batch": b, "dtype": dtype_name,
                    "devices": devices, "samples": n_samples,
                    "solver": {"fast": "ExpRK4", "rk4": "FusedRK4",
                               "accurate": "Tsit5+PIDController"}[integrator.method],
                    "steps_per_sample": n_sub,
                    "rhs_per_sample": None if n_sub is None else 4 * n_sub,
                    "tolerances": None if fixed else [integrator.rtol, integrator.atol],
                    "samples_per_s": b * n_samples / best,
                    "samples_per_s_median": b * n_samples / med,
                    "solver_steps_per_s": (None if n_sub is None
                                           else b * n_samples * n_sub / best),
                    "lower_s": lower_s, "compile_s": compile_s, "first_run_s": first_s,
                    "run_s": best, "run_median_s": med, "repeats": len(runs),
                    "cpu_s": min(cpu), "samples_per_cpu_s": b * n_samples / min(cpu),
                    "platform": jax.devices()[0].platform,
                    "ok_fraction": float(ok.mean()),
                    **accuracy_on_timed(integrator, kind, dtype, b, n_samples, seed,
                                        references.get(str(b))),
                })
                acc = rows[-1]["accuracy_on_timed"]
                print(f"  {impl:28s} {dtype_name} B={b:5d} dev={devices}: "
                      f"{rows[-1]['samples_per_s']:.3e} samples/s, compile {compile_s:.1f} s"
                      f", accuracy {'n/a' if acc is None else format(acc, '.1e')}",
                      flush=True)
                del out, args
    return rows


def _rollout_subprocess(cfg: dict, devices: int) -> tuple[list[dict], dict]:
    """Run `rollout_rows` in a fresh process with `devices` host devices."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
    env["JAX_PLATFORMS"] = "cpu"  # host devices
    env["MVEM_FDI_CACHE"] = "off"
    root = str(Path(__file__).resolve().parents[3])  # above the `fdi` package
    env["PYTHONPATH"] = os.pathsep.join([root, env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    cmd = [sys.executable, "-m", "fdi.commands.bench._rollout", "--_worker", json.dumps(
        {**cfg, "devices": devices})]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=root)
    if proc.returncode != 0:
        raise RuntimeError(f"bench worker ({devices} devices) failed:\n{proc.stderr[-4000:]}")
    for line in proc.stdout.splitlines()[::-1]:
        if line.startswith("BENCH_WORKER_JSON "):
            res = json.loads(line[len("BENCH_WORKER_JSON "):])
            return res["rows"], res["peak_memory"]
    raise RuntimeError(f"bench worker printed no result:\n{proc.stdout[-2000:]}")


def _worker(cfg: dict) -> None:
    rows = rollout_rows(cfg["batches"], cfg["dtypes"], cfg["samples"], cfg["repeats"],
                        cfg["devices"], cfg["seed"], cfg.get("vmap_batches", ()),
                        cfg.get("steps_per_second"), cfg.get("diffrax_batches", ()),
                        cfg.get("references"), cfg.get("rk4_min_steps"))
    print("BENCH_WORKER_JSON " + json.dumps({"rows": rows, "peak_memory": _peak_memory()}),
          flush=True)



if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--_worker":
        _worker(json.loads(sys.argv[2]))
        sys.exit(0)
    sys.exit("usage: python -m fdi.commands.bench._rollout --_worker CFG_JSON (bench's worker)")
