"""The benchmark suite's set-up (`mvem-fdi bench`): sizes, the timed scenarios, the
model and integrators, the timer, and what is recorded about the machine."""

from __future__ import annotations

import os
import platform
import resource
import time

import numpy as np

BATCHES = (1, 64, 1024, 8192)
N_SAMPLES = 2070
VMAP_BATCHES = (1024,)
DIFFRAX_BATCHES = (1024,)
RLS_UNITS = (15, 50, 250)
DT = 0.1


# --------------------------------------------------------------------------- set-up


def _jax_setup():
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 rows; float32 rows cast explicitly
    jax.config.update("jax_enable_compilation_cache", False)  # honest compile times
    return jax


WOT_EVERY = 4  # every 4th scenario (index 3, 7, ...) runs a wide-open-throttle schedule
WOT_RANGE_DEG = (20.0, 90.0)


def _scenarios(n_batch: int, n_samples: int, seed: int, dtype):
    """Seeded sweep-like scenarios: PRBS-excited RAS schedules between 20 and 60 deg,
    every `WOT_EVERY`-th between 20 and 90 deg (wide open throttle, where the manifold
    dynamics are fastest); one fault each (kind and signed magnitude at random, active
    from 20 % to 60 % of the run)."""
    jax = _jax_setup()
    import jax.numpy as jnp

    import mvem_jax as mj

    keys = jax.random.split(jax.random.key(seed), n_batch)
    part = jax.vmap(lambda k: mj.make_schedule("prbs", k, n_samples))(keys)
    lo, hi = WOT_RANGE_DEG
    wot = jax.vmap(lambda k: mj.make_schedule("prbs", k, n_samples, low_deg=lo,
                                              high_deg=hi))(keys)
    is_wot = (np.arange(n_batch) % WOT_EVERY) == WOT_EVERY - 1
    sched = jax.tree.map(lambda a, b: jnp.where(
        jnp.asarray(is_wot).reshape((-1,) + (1,) * (a.ndim - 1)), b, a), part, wot)
    rng = np.random.default_rng(seed)
    n_kinds = len(mj.FAULT_NAMES)
    kind = rng.integers(0, n_kinds, n_batch)
    mag = np.zeros((n_batch, n_kinds))
    mag[np.arange(n_batch), kind] = rng.uniform(0.05, 0.15, n_batch) * rng.choice([-1, 1],
                                                                                  n_batch)
    t_end = n_samples * DT
    faults = mj.FaultSet(jnp.asarray(mag, dtype),
                         jnp.full((n_batch, n_kinds), 0.2 * t_end, dtype),
                         jnp.full((n_batch, n_kinds), 0.6 * t_end, dtype))
    return (jnp.asarray(sched.throttle_deg, dtype), jnp.asarray(sched.fuel_offset_kg_s, dtype),
            faults)


_CONTROLLER = []


def _model(dtype):
    """Parameters and the calibrated controller (calibrated once in float64, then cast)."""
    jax = _jax_setup()
    import jax.numpy as jnp

    import mvem_jax as mj

    P = mj.EngineParams()
    if not _CONTROLLER:
        _CONTROLLER.append(mj.default_controller(P))
    C = _CONTROLLER[0]
    cast = lambda t: jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)
    return cast(P), cast(C)


def _integrator(steps_per_second: int | None):
    """The library's default (fast) integrator, or it at `steps_per_second`."""
    import mvem_jax as mj

    return mj.Integrator() if steps_per_second is None else mj.Integrator(
        steps_per_second=int(steps_per_second))


def _rk4_40():
    """The reference: classical RK4, 40 equal steps per 0.1-s sample."""
    import mvem_jax as mj

    return mj.Integrator(method="rk4", steps_per_second=400)


# The plain-Diffrax row: per-sample diffeqsolve(Tsit5(), PIDController(rtol, atol)), the
# loosest of rtol 1e-3/1e-4/1e-5 (atol 1e-4·rtol) meeting the accuracy contract on the
# stiff cases of tests/test_solver.py in float32 and float64 (worst errors 2.5e-2,
# 8.8e-3 and 2.3e-4).
DIFFRAX_TOL = (1e-5, 1e-9)


def _memory(compiled) -> dict:
    """XLA's memory analysis of a compiled executable [MiB]: `temp` (the buffers the
    program allocates while it runs: a reverse pass's stored intermediates), arguments,
    outputs, and their sum as the program's peak estimate."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        m = None
    if m is None:
        return {"peak_mib": None}
    mib = lambda x: float(x) / 2**20
    temp, arg, out = (mib(getattr(m, k, 0)) for k in (
        "temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes"))
    return {"temp_mib": temp, "argument_mib": arg, "output_mib": out,
            "peak_mib": temp + arg + out}


def _time(fn, args, repeats: int, cpu_times: list | None = None,
          memory: dict | None = None):
    """(lower_s, compile_s, first_run_s, [run_s...], outputs) with block_until_ready.

    `cpu_times`, if given, receives the process CPU time of each timed run (all
    threads): on a shared machine, scenario-samples per CPU-second is the steadier
    number; wall time is the one reported as throughput. `memory`, if given, receives
    the compiled executable's memory analysis (`_memory`)."""
    jax = _jax_setup()
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    if memory is not None:
        memory.update(_memory(compiled))
    out = jax.block_until_ready(compiled(*args))
    t3 = time.perf_counter()
    runs = []
    for _ in range(repeats):
        s, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(compiled(*args))
        runs.append(time.perf_counter() - s)
        if cpu_times is not None:
            cpu_times.append(time.process_time() - c)
    return t1 - t0, t2 - t1, t3 - t2, runs, out



# --------------------------------------------------------------------------- machine


def _peak_memory() -> dict:
    self_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    child_kb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return {"self_max_rss_mib": self_kb / 1024, "children_max_rss_mib": child_kb / 1024}


def _machine() -> dict:
    jax = _jax_setup()
    model = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "cpus_usable": affinity,
            "platform": platform.platform(), "python": platform.python_version(),
            "jax_backend": jax.default_backend(),
            "jax_devices": [str(d) for d in jax.devices()]}


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for name in ("jax", "jaxlib", "diffrax", "equinox", "numpy", "scipy", "optimistix",
                 "optax"):
        try:
            out[name] = md.version(name)
        except md.PackageNotFoundError:
            out[name] = None
    return out


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


