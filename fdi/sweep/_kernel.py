"""The sweep kernel: one jitted call simulates, diagnoses and scores a chunk of scenarios.

    schedules and fault sets (vmapped, drawn exactly as `fdi.run_scenario` draws them) ->
    the closed loop of the whole chunk (`mvem_jax.simulate_closed_loop_batch`, equal to
    `vmap(run_scenario)` to rounding; or that vmap itself, `SweepSpec(rollout="vmap")`) ->
    vmapped `fdi.diagnose` (or `fdi.diagnose_adaptive` with an `fdi.Adaptation`) ->
    `fdi.scenario_metrics` (docs/scoring.md) -> a per-sample score for the ROC and its
    counts on a grid of band scales (`fdi.roc_counts`)

Only small per-scenario results (`ScenarioResult`) leave the device. The detector, the
adaptation, the engine and its ECU are dynamic arguments; the `SweepSpec` is static.

Failure is data, never an exception: a scenario whose rollout is not `ok` (solver failure,
a stalled engine) or whose diagnosis is non-finite gets `ok = False`, its metrics are NaN
and its counts zero, so sums over scenarios pool only good ones. Non-finite measurements
are replaced by zeros before the detector sees them, so its finiteness checks
(`eqx.error_if`) cannot abort the whole chunk.

Protocol of the scores:

- *ROC score*: s(k) = max_c min_{j < N} |e_f,c(k−j) − m_c| / h_c, the band exceedance
  (`fdi.band_exceedance`) of each channel held for the detector's N consecutive samples;
  s(k) > α exactly where the detector with every band scaled by α about its centre alarms,
  so α = 1 is the detector itself and the grid of α traces its ROC. With an adaptation
  the residuals are those of the adapted detector, whose freezes follow its alarms at
  α = 1.
- *Magnitude 0* (no fault): "detected" is an alarm in the fault's nominal detection
  window [k_on, k_off + grace) — a false detection — so detectability curves start at
  the false-detection probability; TDR, isolation and their delays are undefined (NaN).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import mvem_jax as mj

from .._detection._detector import Detector, diagnose
from .._detection._thresholds import consecutive_score
from .._diagnosis._adapt import Adaptation, diagnose_adaptive
from .._labels import N_CLASSES
from .._scenarios import inputs_of, run_scenario
from .._scoring._metrics import scenario_metrics
from .._scoring._roc import roc_counts
from ._engine import NO_SENSORS, plant_params, sensor_options
from ._grid import STAIRCASE_STEP_DEG, ScenarioGrid, SweepSpec
from ._host import per_device


class ScenarioResult(eqx.Module):
    """Per-scenario results of `sweep_kernel` (a leading chunk axis under `vmap`).

    Rates and delays are NaN where undefined or where `ok` is False; counts are 0 where
    `ok` is False, so sums over scenarios pool only good ones.
    """

    ok: Bool[Array, ""]
    detected: Bool[Array, ""]
    delay_s: Float[Array, ""]
    tdr: Float[Array, ""]
    far: Float[Array, ""]
    isolated_as: Int[Array, ""]  # most frequent decision over the alarmed fault samples
    isolated: Bool[Array, ""]
    isolation_delay_s: Float[Array, ""]
    peak_score: Float[Array, ""]  # max ROC score over the scored detection window
    n_faulty: Int[Array, ""]
    n_detected: Int[Array, ""]
    n_fault_free: Int[Array, ""]
    n_false_alarms: Int[Array, ""]
    isolation_correct: Int[Array, ""]
    isolation_detected: Int[Array, ""]
    confusion: Int[Array, "k k"]  # C[i, j]: samples of true class j decided as i
    roc_detected: Int[Array, " t"]
    roc_false_alarms: Int[Array, " t"]


def _staircase(n: int, low, high, hold, dtype):
    """Up from `low` to `high` in 5-deg steps, each held `hold` samples, and back down,
    repeated; traced bounds and hold (so one compile serves every staircase)."""
    n_levels = jnp.floor((high - low) / STAIRCASE_STEP_DEG + 1e-9).astype(jnp.int32) + 1
    period = jnp.maximum(2 * n_levels - 2, 1)
    seg = (jnp.arange(n, dtype=jnp.int32) // hold) % period
    level = jnp.where(seg < n_levels, seg, period - seg)
    return jnp.minimum(low + STAIRCASE_STEP_DEG * level.astype(dtype), high)


def _fault_set(sc: ScenarioGrid, dt: float, dtype) -> mj.FaultSet:
    sel = jnp.arange(len(mj.FAULT_NAMES)) == sc.fault
    zero = jnp.zeros((), dtype)
    # Half a sample early, like `table4_faults`: the window is samples k_on .. k_off-1.
    on = (sc.k_on.astype(dtype) - 0.5) * dt
    end = (sc.k_off.astype(dtype) - 0.5) * dt
    return mj.FaultSet(jnp.where(sel, sc.magnitude.astype(dtype), zero),
                       jnp.where(sel, on, zero), jnp.where(sel, end, jnp.inf))


def _key(sc: ScenarioGrid, spec: SweepSpec):
    """The scenario's key; split as `run_scenario` splits it (schedule, noise)."""
    return jax.random.split(jax.random.fold_in(jax.random.key(spec.seed), sc.seed))


def scenario_inputs(sc: ScenarioGrid, spec: SweepSpec, dtype):
    """One scenario's throttle (N,), fuel offset (N,), `FaultSet` and noise key, exactly
    as `run_scenario` draws them (a staircase has no fuel offset)."""
    k_sched, k_noise = _key(sc, spec)
    faults = _fault_set(sc, spec.dt, dtype)
    low, high = sc.low_deg.astype(dtype), sc.high_deg.astype(dtype)
    if spec.staircase:
        throttle = _staircase(spec.n_samples, low, high, sc.hold_min, dtype)
        return throttle, jnp.zeros_like(throttle), faults, k_noise
    sched = mj.make_schedule("prbs", k_sched, spec.n_samples,
                             amplitude_kg_s=sc.amplitude.astype(dtype), low_deg=low,
                             high_deg=high, hold_min_samples=sc.hold_min,
                             hold_max_samples=sc.hold_max)
    return sched.throttle_deg, sched.fuel_offset_kg_s, faults, k_noise


def simulate_one(params, controller, sc: ScenarioGrid, spec: SweepSpec) -> mj.Trajectory:
    """The closed-loop rollout of one scenario by `run_scenario` (the `"vmap"` rollout
    and the reference of the batched one) on the scenario's plant (`sc.engine`,
    `spec.options`, `spec.sensors`, `spec.plant`)."""
    dtype = jnp.result_type(params.p_a)
    params = plant_params(params, sc.engine)
    plant = spec.make_plant()
    key = jax.random.fold_in(jax.random.key(spec.seed), sc.seed)
    faults = _fault_set(sc, spec.dt, dtype)
    if spec.staircase or spec.options != mj.ModelOptions() or spec.sensors != NO_SENSORS:
        # run_scenario's draw (scenario_inputs) with the plant's model options
        throttle, offset, _, k_noise = scenario_inputs(sc, spec, dtype)
        return mj.simulate_closed_loop(params, controller, throttle,
                                       fuel_offset_kg_s=None if spec.staircase else offset,
                                       dt=spec.dt, faults=faults,
                                       noise=jnp.asarray(spec.noise, dtype), key=k_noise,
                                       options=spec.options, integrator=spec.integrator,
                                       sensors=sensor_options(spec.sensors), plant=plant)
    schedule = dict(low_deg=sc.low_deg.astype(dtype), high_deg=sc.high_deg.astype(dtype),
                    hold_min_samples=sc.hold_min, hold_max_samples=sc.hold_max)
    return run_scenario(params, controller, key, faults, sc.amplitude.astype(dtype),
                        jnp.asarray(spec.noise, dtype), n_samples=spec.n_samples, dt=spec.dt,
                        schedule=schedule, integrator=spec.integrator, plant=plant)


def simulate_chunk(params, controller, chunk: ScenarioGrid, spec: SweepSpec,
                   mesh=None) -> mj.Trajectory:
    """The rollouts of a chunk (leading axis C): `vmap` of `simulate_one`, or the
    structure-of-arrays `simulate_closed_loop_batch` (same scenarios, same time grid and
    RK4 steps; equal to rounding), sharded over `mesh` by its `shard_map`."""
    if spec.rollout == "vmap":
        return jax.vmap(lambda sc: simulate_one(params, controller, sc, spec))(chunk)
    P = jax.sharding.PartitionSpec
    dtype = jnp.result_type(params.p_a)
    throttle, offset, faults, k_noise = per_device(
        jax.vmap(lambda sc: scenario_inputs(sc, spec, dtype)), mesh, (P("scenario"),))(chunk)
    # Not inside a shard_map of ours: its steady-state Newton solve does not accept the
    # per-device shapes there; it shards its own rollout.
    return mj.simulate_closed_loop_batch(
        plant_params(params, chunk.engine), controller, throttle, fuel_offset_kg_s=offset,
        dt=spec.dt, faults=faults, noise=jnp.asarray(spec.noise, dtype), key=k_noise,
        options=spec.options, sensors=sensor_options(spec.sensors),
        integrator=spec.integrator, record="outputs", plant=spec.make_plant(),
        block_size=spec.block_size, mesh=mesh)


def _finite(*xs) -> Bool[Array, ""]:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def score_one(det: Detector, adapt: Adaptation | None, traj: mj.Trajectory, sc: ScenarioGrid,
              spec: SweepSpec) -> ScenarioResult:
    """Diagnose one rollout (by `diagnose`, or `diagnose_adaptive` with `adapt`) and score
    it (docs/scoring.md, protocol of the module docstring)."""
    n, W, G, dt = spec.n_samples, spec.warmup, spec.grace, spec.dt
    u, y = inputs_of(traj), traj.y_meas
    sim_ok = traj.ok & _finite(u, y)
    # A failed rollout may hold NaN/inf: the detector checks its inputs with eqx.error_if,
    # which would abort the whole chunk, so it sees zeros there (its result is discarded).
    u = jnp.where(jnp.isfinite(u), u, 0.0)
    y = jnp.where(jnp.isfinite(y), y, 0.0)
    d = diagnose(det, u, y) if adapt is None else diagnose_adaptive(det, adapt, u, y)
    ok = sim_ok & _finite(d.y_hat, d.filtered, d.scores_filtered)
    labels = traj.label
    m = scenario_metrics(d.alarm, labels, dt=dt, warmup=W, grace=G, decision=d.decision,
                         max_events=1)
    fdt = d.filtered.dtype
    k = jnp.arange(n)
    live = k >= W
    in_fault = (k >= sc.k_on) & (k < sc.k_off)
    in_window = (k >= sc.k_on) & (k < jnp.minimum(sc.k_off + G, n))
    # magnitude 0: the nominal window's false detection (module docstring)
    hits = d.alarm & live & in_window
    any_hit = jnp.any(hits)
    nominal_delay = jnp.where(any_hit, (jnp.argmax(hits) - sc.k_on).astype(fdt) * dt,
                              jnp.nan)
    faulty = sc.magnitude != 0
    detected = jnp.where(faulty, m.events.detected[0], any_hit)
    delay = jnp.where(faulty, m.events.detection_delay[0], nominal_delay)
    w = (d.alarm & live & in_fault).astype(fdt)
    hist = w @ jax.nn.one_hot(d.decision, N_CLASSES, dtype=fdt)
    isolated_as = jnp.where(jnp.sum(w) > 0, jnp.argmax(hist), 0).astype(jnp.int32)
    nan = jnp.full((), jnp.nan, fdt)
    isolated = faulty & m.events.isolated[0]
    iso_delay = jnp.where(faulty, m.events.isolation_delay[0], nan)

    score = consecutive_score(d.filtered, det.thresholds.lower, det.thresholds.upper,
                              det.n_consecutive)
    peak = jnp.max(jnp.where(live & in_window, score, -jnp.inf))
    scales = jnp.asarray(spec.roc_scales, fdt)
    roc = roc_counts(score, labels, scales, warmup=W, grace=G)

    c = m.counts
    izero = lambda x: jnp.where(ok, x, jnp.zeros_like(x))
    fnan = lambda x: jnp.where(ok, x, nan)
    return ScenarioResult(
        ok=ok, detected=ok & detected, delay_s=fnan(delay), tdr=fnan(m.tdr),
        far=fnan(m.far), isolated_as=jnp.where(ok, isolated_as, -1),
        isolated=ok & isolated, isolation_delay_s=fnan(iso_delay), peak_score=fnan(peak),
        n_faulty=izero(c.n_faulty), n_detected=izero(c.n_detected),
        n_fault_free=izero(c.n_fault_free), n_false_alarms=izero(c.n_false_alarms),
        isolation_correct=izero(m.isolation_correct),
        isolation_detected=izero(m.isolation_detected),
        confusion=izero(m.confusion_counts), roc_detected=izero(roc.n_detected),
        roc_false_alarms=izero(roc.n_false_alarms))


def sweep_kernel(det: Detector, adapt: Adaptation | None, params: mj.EngineParams,
                 controller, chunk: ScenarioGrid, *, spec: SweepSpec,
                 mesh=None) -> ScenarioResult:
    """Simulate, diagnose and score every scenario of `chunk` (jit it): the detector `det`
    (adapted online by `adapt`, or fixed for None) watches the plants of `chunk`, each the
    engine `params` with the chunk's dispersed fields, run by the ECU `controller`.

    With a `mesh`, the schedules and the scoring run per device under `shard_map` (each
    device its slice; scenarios never communicate), so that the detector's `eqx.error_if`
    checks (conditionals the SPMD partitioner would pin to one device) stay per device."""
    P = jax.sharding.PartitionSpec
    trajs = simulate_chunk(params, controller, chunk, spec, mesh)
    score = jax.vmap(lambda d, a, tr, sc: score_one(d, a, tr, sc, spec),
                     in_axes=(None, None, 0, 0))
    return per_device(score, mesh, (P(), P(), P("scenario"), P("scenario")))(
        det, adapt, trajs, chunk)


def result_schema(spec: SweepSpec) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The per-scenario shape and host dtype of every `ScenarioResult` field (`to_host`):
    booleans, int64 counts, float64 rates (float32 results are widened exactly)."""
    n_roc = len(spec.roc_scales)
    out = {}
    for f in dataclasses.fields(ScenarioResult):
        shape = {"confusion": (N_CLASSES, N_CLASSES), "roc_detected": (n_roc,),
                 "roc_false_alarms": (n_roc,)}.get(f.name, ())
        kind = ("bool" if f.name in ("ok", "detected", "isolated") else
                "float" if f.name in ("delay_s", "tdr", "far", "isolation_delay_s",
                                      "peak_score") else "int")
        out[f.name] = (shape, np.dtype({"bool": np.bool_, "int": np.int64,
                                        "float": np.float64}[kind]))
    return out


def to_host(res: ScenarioResult, spec: SweepSpec, n_real: int | None = None
            ) -> dict[str, np.ndarray]:
    """A chunk's results as NumPy arrays of `result_schema`'s dtypes (the first `n_real`
    rows: the padding dropped)."""
    res = jax.device_get(res)
    schema = result_schema(spec)
    return {k: np.asarray(getattr(res, k))[:n_real].astype(dt) for k, (_, dt) in
            schema.items()}


def empty_results(spec: SweepSpec, n: int) -> dict[str, np.ndarray]:
    """`n` rows of zeros in `result_schema`'s layout."""
    return {k: np.zeros((n, *shape), dt) for k, (shape, dt) in result_schema(spec).items()}
