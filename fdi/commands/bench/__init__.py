"""`mvem-fdi bench [--quick] --out FILE.json`: the benchmark suite.

Measures, in one run on one machine:

- **rollout**: closed-loop rollout throughput (scenario-samples per second) at batch 1,
  64, 1024, 8192 × 2070 samples of 0.1 s, float32 and float64, on one device and on two
  host devices (a subprocess with `XLA_FLAGS=--xla_force_host_platform_device_count=2`,
  the batch sharded with `shard_map` over a 1-D mesh). Rows by `implementation`:
  `batched_exprk4` (the sweep kernel `mvem_jax._batched.simulate_closed_loop_batch` with
  the default integrator, `ExpRK4`), `rk4_40` (the same kernel with classical RK4, 40
  steps per sample: the reference row), `vmap_simulate_closed_loop` (the library's
  per-scenario path, vmapped) and `diffrax_tsit5_pid_rtol…` (what a JAX user writes
  first: `vmap` over per-sample `diffeqsolve(Tsit5(), PIDController(...))`, at the
  loosest tolerance that met the contract). Every row carries `accuracy_on_timed`: the
  worst relative error against the adaptive reference (`mj.ACCURATE`, float64) on every
  sample of a seeded subset of ≤ 64 of the timed scenarios, faulty ones included.
  Lowering, compilation, the first run and the steady state are timed separately
  (`lower`/`compile`, `block_until_ready`, best and median of the repeats). JAX's
  persistent compilation cache is off, so compile times are real.
- **baselines**, measured in the same run on the same scenarios: SciPy `solve_ivp`, one
  call per 0.1-s sample as users write it (RK45 and LSODA, rtol 1e-6), on a few
  scenarios and extrapolated; a NumPy RK4 vectorised over scenarios with a Python loop
  over time and the rk4_40 row's steps, on a few samples and extrapolated
  (`fdi/commands/bench/_numpy_mvem.py`, a NumPy transcription of the model).
- **ratios**: headline ones per core and in one dtype (SciPy float64 on one core against
  our best float64 row meeting the contract, per device; NumPy RK4 against rk4_40 per
  device), the best row against rk4_40 and the plain-Diffrax row, cross-dtype ones last.
- **accuracy**: the kernel (default integrator and rk4_40, float32 and float64) against
  the adaptive Diffrax path on a few healthy scenarios, max relative error per output.
- **rls**: `fdi.fit_rls` at 15/50/250 hidden units over 2070 samples (float64).
- **grad_epoch**: one gradient step through a 2070-sample rollout against one forward
  rollout: the closed-loop MVEM (d loss / d K_p through `simulate_closed_loop`, reverse
  mode as `ratio`, forward mode beside it) and the NARX free-run simulation loss
  (`fdi.simulation_loss`).
- **machine**, **versions**, **peak_memory** (`getrusage` max RSS), the load average
  before and after (timings on a shared machine are only as good as its idleness).

Writes FILE.json, FILE.md (tables) and FILE.png (throughput vs batch size).
Run: `python -m fdi.commands.bench [--quick] --out results/bench/bench.json`.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from .._argtypes import SEED, integer
from . import _report
from ._accuracy import find_rk4_min, reference_states
from ._report import ACCURACY_SUBSET, DEVICES, DTYPES
from ._report import readme_table as readme_table
from ._rollout import _rollout_subprocess, rollout_rows
from ._sections import accuracy, baselines, grad_epoch, rls_timings
from ._setup import (
    BATCHES,
    DIFFRAX_BATCHES,
    DIFFRAX_TOL,
    DT,
    N_SAMPLES,
    RLS_UNITS,
    VMAP_BATCHES,
    _jax_setup,
    _load,
    _machine,
    _peak_memory,
    _versions,
)

# --------------------------------------------------------------------------- main


def main(*, quick: bool = False, seed: int = 0, out_dir: str | Path = "results/bench",
         out: str | Path | None = None, batches=None, samples: int | None = None,
         devices=None, steps_per_second: int | None = None,
         machine_note: str | None = None) -> dict:
    """Run the benchmark suite; write JSON, Markdown and PNG; return the dict.

    **Arguments:**
    - `quick`: tiny batches and samples, one device, for smoke tests (< 30 s idle).
    - `seed`: scenario seed. `out_dir`/`out`: where to write (`out` wins: FILE.json).
    - `batches`, `samples`, `devices`: override the rollout grid.
    - `steps_per_second`: RK4 steps per simulated second for every JAX and NumPy run
      (default: the library's `Integrator()` default).
    - `machine_note`: free text kept as `machine.note` (e.g. whether the machine was
      shared while it ran).
    """
    jax = _jax_setup()
    load_before = _load()
    t_start = time.perf_counter()
    if quick:
        cfg = dict(batches=list(batches or (4,)), dtypes=list(DTYPES),
                   samples=samples or 20, repeats=3, seed=seed, vmap_batches=[],
                   diffrax_batches=list(batches or (4,))[:1],
                   steps_per_second=steps_per_second)
        devices = tuple(devices or (1,))
        scipy_cfg = (1, 40, 8, 5)
        acc_cfg = None  # the rows' accuracy_on_timed covers it; tests/test_solver.py
        rls_cfg = (RLS_UNITS, 300, 3)
        grad_cfg = (3, False)
    else:
        cfg = dict(batches=list(batches or BATCHES), dtypes=list(DTYPES),
                   samples=samples or N_SAMPLES, repeats=5, seed=seed,
                   vmap_batches=[b for b in VMAP_BATCHES if b in (batches or BATCHES)],
                   diffrax_batches=[b for b in DIFFRAX_BATCHES if b in (batches or BATCHES)],
                   steps_per_second=steps_per_second)
        devices = tuple(devices or DEVICES)
        scipy_cfg = (2, 2070, 1024, 20)
        acc_cfg = (2, 2070)
        rls_cfg = (RLS_UNITS, N_SAMPLES, 5)
        grad_cfg = (3, True)
    rows, worker_mem, sections = [], {}, {}
    tic = time.perf_counter()
    ref_dir = tempfile.TemporaryDirectory(prefix="mvem-bench-ref-")
    print(f"adaptive references ({ACCURACY_SUBSET} scenarios of each batch)", flush=True)
    cfg["references"] = {
        str(b): str(reference_states(b, cfg["samples"], seed,
                                     Path(ref_dir.name) / f"ref_{b}.npz"))
        for b in sorted(set(cfg["batches"]) | set(cfg["vmap_batches"])
                        | set(cfg["diffrax_batches"]))}
    # rk4_min: searched on the batch the headline ratios use (1024 if timed, else the
    # largest), float64 (the integrator's error without float32 rounding)
    b_min = 1024 if 1024 in cfg["batches"] else max(cfg["batches"])
    print(f"rk4_min: the fewest RK4 steps per sample meeting {_report.CONTRACT:g} "
          f"(batch {b_min})", flush=True)
    rk4_min = find_rk4_min(b_min, cfg["samples"], seed, cfg["references"][str(b_min)])
    cfg["rk4_min_steps"] = rk4_min["steps_per_sample"]
    sections["references"] = time.perf_counter() - tic
    tic = time.perf_counter()
    for dev in devices:
        print(f"rollout on {dev} device(s)", flush=True)
        if dev == 1 and jax.device_count() >= 1 and not os.environ.get("MVEM_BENCH_SUBPROC"):
            rows += rollout_rows(cfg["batches"], cfg["dtypes"], cfg["samples"],
                                 cfg["repeats"], 1, seed, cfg["vmap_batches"],
                                 steps_per_second, cfg["diffrax_batches"], cfg["references"],
                                 cfg["rk4_min_steps"])
        else:
            r, worker_mem[str(dev)] = _rollout_subprocess(cfg, dev)
            rows += r
    sections["rollout"] = time.perf_counter() - tic
    ref_dir.cleanup()
    cfg.pop("references")

    def timed(name, fn, *a, **k):
        print(name, flush=True)
        t = time.perf_counter()
        r = fn(*a, **k)
        sections[name] = time.perf_counter() - t
        return r

    base, jax_run = timed("baselines", baselines, *scipy_cfg, seed,
                          steps_per_second=steps_per_second)
    acc = ({"skipped": "quick mode (tests/test_batched.py checks the contract)"}
           if acc_cfg is None else timed("accuracy", accuracy, *acc_cfg, jax_run,
                                         steps_per_second))
    rls = timed("rls", rls_timings, *rls_cfg, seed)
    grad = timed("grad_epoch", grad_epoch, grad_cfg[0], seed, jax_run, mvem=grad_cfg[1])
    res = {
        "rollout": rows, "baselines": base, "accuracy": acc,
        "rls": rls, "grad_epoch": grad, "rk4_min": rk4_min,
        "ratios": _report.ratios(rows, base),
        "targets": _report.targets(rows, acc, grad),
        "machine": {**_machine(), "note": machine_note},
        "versions": _versions(),
        "peak_memory": {**_peak_memory(), "workers": worker_mem},
        "load_average_before": load_before, "load_average_after": _load(),
        "config": {"quick": quick, "seed": seed, **cfg, "devices": list(devices),
                   "dt": DT, "compilation_cache": "off",
                   "kernel": "mvem_jax._batched.simulate_closed_loop_batch",
                   "diffrax_tolerances": list(DIFFRAX_TOL),
                   "accuracy_subset": ACCURACY_SUBSET},
        "wall_s": time.perf_counter() - t_start, "section_wall_s": sections,
    }
    path = Path(out) if out is not None else Path(out_dir) / "bench.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=2))
    tmp.replace(path)  # atomically
    path.with_suffix(".md").write_text(_report.markdown(res))
    _report.plot(res, path.with_suffix(".png"))
    print(f"wrote {path}, {path.with_suffix('.md')}, {path.with_suffix('.png')}")
    return res


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register `mvem-fdi bench` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "bench", help="benchmark suite: rollout throughput, baselines, RLS, gradients",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    p.add_argument("--out", required=True, help="FILE.json (FILE.md and FILE.png beside it)")
    p.add_argument("--seed", type=SEED, default=0, help="base seed of the timed scenarios")
    p.add_argument("--batches", default=None,
                   help="comma-separated batch sizes (default 1,64,1024,8192)")
    p.add_argument("--samples", type=integer(2), default=None, help="samples per scenario")
    p.add_argument("--devices", default=None, help="comma-separated device counts (1,2)")
    p.add_argument("--steps-per-second", type=integer(1), default=None,
                   help="steps per simulated second of the default (fast) integrator rows "
                        "(default: the library's Integrator(); rk4_40 keeps 40 per sample)")
    p.add_argument("--device", choices=("cpu", "gpu"), default="cpu",
                   help="cpu: the full suite on host devices; gpu: the rollout throughput "
                        "curve on one accelerator at 1e3..1e6 scenarios (--batches to change)")
    p.add_argument("--machine-note", default=None,
                   help="text kept in the result as machine.note (e.g. 'shared with other "
                        "jobs')")
    p.set_defaults(func=cmd_bench)
    return p


def cmd_bench(args) -> int:
    split = lambda s: None if s is None else tuple(int(x) for x in s.split(","))
    if getattr(args, "device", "cpu") == "gpu":
        from . import _gpu

        _gpu.main(args.out, batches=split(args.batches) or _gpu.GPU_BATCHES,
                        samples=args.samples or N_SAMPLES, seed=args.seed)
        return 0
    main(quick=args.quick, seed=args.seed, out=args.out, batches=split(args.batches),
         samples=args.samples, devices=split(args.devices),
         steps_per_second=args.steps_per_second,
         machine_note=getattr(args, "machine_note", None))
    return 0
