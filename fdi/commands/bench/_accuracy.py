"""Accuracy on the timed batch (`mvem-fdi bench`): the error of each row's integrator on
the *states* against an adaptive solve at rtol 1e-10, and the fewest classical-RK4
steps per sample that meet the contract (the `rk4_min` row).

The states, not the measured outputs: the measurement path (sensor gains, the AFR
sensor's lag state) is the same function of the state for every integrator, so an
error on the outputs mixes integrator error with that path; the state error is the
integrator's alone. Per scenario and state, the error is the worst over samples of
|x − x_ref| / |x_ref| (every state is positive on these scenarios); a row's
`accuracy_on_timed` is the worst over states and scenarios of the seeded subset, wide-
open-throttle schedules included.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._report import ACCURACY_SUBSET, CONTRACT
from ._setup import DT, WOT_EVERY, _jax_setup, _model, _scenarios

REFERENCE_RTOL, REFERENCE_ATOL = 1e-10, 1e-12
# classical-RK4 steps per 0.1-s sample tried for `rk4_min`, in order: a bracket, then
# bisection between the last failing and first passing counts
RK4_BRACKET = (10, 20, 40, 80, 160)


def accuracy_subset(b: int, seed: int) -> np.ndarray:
    """The seeded subset of a timed batch of `b` whose accuracy is measured (all if
    b <= ACCURACY_SUBSET)."""
    if b <= ACCURACY_SUBSET:
        return np.arange(b)
    return np.sort(np.random.default_rng(seed + 1).choice(b, ACCURACY_SUBSET, replace=False))


def _subset(b, n_samples, seed, dtype):
    jax = _jax_setup()
    idx = accuracy_subset(b, seed)
    return idx, jax.tree.map(lambda x: x[idx], _scenarios(b, n_samples, seed, dtype))


def reference_states(b: int, n_samples: int, seed: int, path: Path) -> Path:
    """The adaptive reference (Tsit5, rtol 1e-10, atol 1e-12, float64) on
    `accuracy_subset(b, seed)` of the timed batch, states and outputs, saved to `path`."""
    jax = _jax_setup()
    import mvem_jax as mj

    if path.exists():
        return path
    P, C = _model(np.float64)
    idx, (th, off, faults) = _subset(b, n_samples, seed, np.float64)
    ref = mj.Integrator(method="accurate", rtol=REFERENCE_RTOL, atol=REFERENCE_ATOL)
    acc = jax.jit(jax.vmap(lambda a, o, f: mj.simulate_closed_loop(
        P, C, a, fuel_offset_kg_s=o, faults=f, dt=DT, integrator=ref)))(th, off, faults)
    states = np.stack([np.asarray(x) for x in jax.tree.leaves(acc.state)], axis=-1)
    np.savez(path, idx=idx, states=states, y_meas=acc.y_meas, ok=acc.ok,
             wot=(idx % WOT_EVERY) == WOT_EVERY - 1, max_throttle_deg=np.asarray(th).max(axis=1))
    return path


def _errors(states, ref_states) -> dict:
    """Worst relative state error, per state name and overall."""
    import dataclasses

    import mvem_jax as mj

    names = [f.name for f in dataclasses.fields(mj.EngineState)]
    rel = np.abs(states - ref_states) / np.maximum(np.abs(ref_states), 1e-300)
    per = rel.max(axis=(0, 1))
    return {"worst": float(per.max()) if np.all(np.isfinite(rel)) else float("inf"),
            "by_state": {k: float(v) for k, v in zip(names, per)},
            "worst_per_scenario": rel.max(axis=(1, 2))}


def states_of(integrator, kind: str, dtype, b: int, n_samples: int, seed: int):
    """States (S, N, 7) of the row's path on the accuracy subset, in `dtype`."""
    jax = _jax_setup()
    import mvem_jax as mj

    P, C = _model(dtype)
    _, (th, off, faults) = _subset(b, n_samples, seed, dtype)
    if kind == "batched":
        tr = mj.simulate_closed_loop_batch(P, C, th, fuel_offset_kg_s=off, faults=faults,
                                           dt=DT, integrator=integrator, record="full")
    else:
        tr = jax.jit(jax.vmap(lambda a, o, f: mj.simulate_closed_loop(
            P, C, a, fuel_offset_kg_s=o, faults=f, dt=DT, integrator=integrator)))(
            th, off, faults)
    return np.stack([np.asarray(x, np.float64) for x in jax.tree.leaves(tr.state)], axis=-1)


def accuracy_on_timed(integrator, kind, dtype, b, n_samples, seed, ref_path) -> dict:
    """The row's `accuracy_on_timed` (worst relative state error, see the module) and
    its breakdown."""
    if ref_path is None:
        return {"accuracy_on_timed": None}
    ref = np.load(ref_path)
    e = _errors(states_of(integrator, kind, dtype, b, n_samples, seed), ref["states"])
    wot = ref["wot"]
    return {"accuracy_on_timed": e["worst"], "accuracy_by_state": e["by_state"],
            "accuracy_worst_wot": float(e["worst_per_scenario"][wot].max()) if wot.any()
            else None,
            "accuracy_worst_part_throttle": float(e["worst_per_scenario"][~wot].max())
            if (~wot).any() else None,
            "accuracy_scenarios": int(ref["idx"].size), "accuracy_wot_scenarios": int(wot.sum()),
            "accuracy_max_throttle_deg": float(ref["max_throttle_deg"].max()),
            "accuracy_metric": "states vs adaptive Tsit5 rtol 1e-10",
            "accuracy_reference_ok": bool(np.all(ref["ok"]))}


def find_rk4_min(b: int, n_samples: int, seed: int, ref_path, dtype="float64") -> dict:
    """The fewest classical-RK4 steps per sample whose worst state error on the accuracy
    subset meets the contract: the bracket `RK4_BRACKET`, then bisection. Returns the
    step count and every count tried with its error."""
    import mvem_jax as mj

    ref = np.load(ref_path)["states"]
    tried = {}

    def err(steps):
        if steps not in tried:
            integ = mj.Integrator(method="rk4", steps_per_second=int(round(steps / DT)))
            tried[steps] = _errors(states_of(integ, "batched", np.dtype(dtype), b, n_samples,
                                             seed), ref)["worst"]
            print(f"  rk4 {steps:4d} steps/sample: worst state error {tried[steps]:.2e}",
                  flush=True)
        return tried[steps]

    lo, hi = 0, None  # lo fails (0: nothing tried), hi passes
    for s in RK4_BRACKET:
        if err(s) <= CONTRACT:
            hi = s
            break
        lo = s
    if hi is None:
        return {"steps_per_sample": None, "tried": tried, "dtype": dtype,
                "note": f"no count in {RK4_BRACKET} met {CONTRACT}"}
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if err(mid) <= CONTRACT:
            hi = mid
        else:
            lo = mid
    return {"steps_per_sample": hi, "contract": CONTRACT, "dtype": dtype,
            "tried": {str(k): v for k, v in sorted(tried.items())},
            "searched_on": f"accuracy subset of the batch of {b}"}
