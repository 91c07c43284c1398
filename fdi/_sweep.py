"""Batch fault-scenario sweeps: a grid of scenarios run in fixed-shape, compiled chunks.

The grid (fault × signed magnitude × onset × schedule × seed) is a pytree of arrays with
one leading scenario axis (`ScenarioGrid`). Each chunk of it runs **one** jitted call,
`sweep_kernel`, with no Python loop over scenarios:

    schedules and fault sets (vmapped, drawn exactly as `run_scenario` draws them) ->
    the closed loop of the whole chunk (`mvem_jax`'s structure-of-arrays
    `simulate_closed_loop_batch`, equal to `vmap(run_scenario)` to rounding; or that vmap
    itself, `SweepSpec(rollout="vmap")`) -> vmapped `diagnose` (independent model,
    residuals, bands, classifier, isolation) -> `scenario_metrics` (docs/scoring.md) -> a
    per-sample score for the ROC and its counts on a grid of band scales (`roc_counts`)

and returns only small per-scenario results (`ScenarioResult`): no time series leave the
device. With a sweep's `[engine]` table the grid also carries each scenario's plant (its
dispersed `EngineParams` fields, `fdi._sweep_engine`) and the spec the plant's model
and sensor options; the detector keeps its nominal model. Chunks are padded to a fixed
size (a multiple of the local device count), so one compiled executable serves every
chunk; they bound memory too.

Failure is data, never an exception (`throw=False` semantics): a scenario whose rollout
is not `ok` (solver failure, a stalled engine) or whose diagnosis is non-finite gets
`ok = False`, its metrics are NaN / zero counts, and summaries leave it out (and count
it). Non-finite measurements are replaced by zeros before the detector sees them, so the
detector's own finiteness checks (`eqx.error_if`) cannot abort the whole chunk.

Sharding: the scenario axis of a chunk is placed over the local devices with a
`NamedSharding` on a 1-D `Mesh` (`axis_types=(AxisType.Auto,)`, docs/performance.md point 4).
The schedules and the scoring run per device under `shard_map`, the rollout shards itself
(its own `shard_map`); scenarios never communicate. On a CPU,
`XLA_FLAGS=--xla_force_host_platform_device_count=2` (set before importing jax) makes two
host devices, i.e. both cores.

Results leave the device as NumPy arrays of fixed dtypes (`result_schema`, `to_host`),
chunk by chunk (`iter_chunks`), so a caller can commit each chunk to disk and keep none
in memory (`run_sweep(sink=...)`). Multi-process: each process runs the chunks it is
given on its own local devices (`my_chunks`: i % num_processes == process_id by
default); `fdi.commands._sweep_dist` brings the results to process 0.

Protocol of the scores (stated again in `summary.json`):

- *ROC score*: s(k) = max_c min_{j < N} |e_f,c(k−j) − m_c| / h_c, the band exceedance
  (`band_exceedance`) of each channel held for the detector's N consecutive samples;
  s(k) > α exactly where the detector with every band scaled by α about its centre alarms,
  so α = 1 is the detector itself and the grid of α traces its ROC. With
  `SweepSpec.adapt` the residuals are those of the adapted detector
  (`diagnose_adaptive`), whose freezes follow its alarms at α = 1.
- *Magnitude 0* (no fault): "detected" is an alarm in the fault's nominal detection
  window [k_on, k_off + grace) — a false detection — so detectability curves start at
  the false-detection probability; TDR, isolation and their delays are undefined (NaN).

Length (~620 lines, above the project's ~600): the grid, the kernel and the driver share
`SweepSpec`, `ScenarioGrid` and `ScenarioResult`, and a split would only move these types
away from their one user; the host-side helpers live in `_sweep_host`, the per-scenario
plants in `_sweep_engine`, the command's config, store and outputs in `fdi.commands`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import mvem_jax as mj

from ._detection._detector import Detector, diagnose
from ._detection._thresholds import consecutive_score
from ._diagnosis._adapt import Adaptation, diagnose_adaptive
from ._labels import N_CLASSES
from ._scenarios import inputs_of, run_scenario
from ._scoring._metrics import scenario_metrics
from ._scoring._roc import roc_counts
from ._sweep_engine import NO_SENSORS, EngineSpec, draw_engines, plant_params, sensor_options
from ._sweep_host import (  # noqa: F401  (part of this module's interface)
    ROC_SCALES,
    _per_device,
    available_memory_bytes,
    bytes_per_scenario,
    cast_floats,
    local_mesh,
    my_chunks,
    padded_chunk_size,
)

SCHEDULE_KINDS = ("staircase", "ras", "prbs")
ROLLOUTS = ("batched", "vmap")
STAIRCASE_STEP_DEG = 5.0  # the paper's staircase (section 4.2): 5-deg steps


# ------------------------------------------------------------------------------ the grid


@dataclasses.dataclass(frozen=True)
class FaultAxis:
    """One `[[fault]]` entry: a fault kind with its magnitudes, onsets and duration."""

    name: str
    magnitudes: tuple[float, ...]  # signed fractions
    onsets_s: tuple[float, ...]  # s
    duration_s: float  # s; inf = to the end of the run


@dataclasses.dataclass(frozen=True)
class ScheduleAxis:
    """One throttle schedule (`[schedule]`): the RAS bounds and the fuel PRBS amplitude.

    `kind="staircase"` is the paper's staircase: `low_deg` to `high_deg` in 5-deg steps,
    each held `hold_min_samples`, then back down, repeated (seeds vary the noise only).
    """

    kind: str = "ras"
    low_deg: float = 20.0
    high_deg: float = 60.0
    hold_min_samples: int = 10
    hold_max_samples: int = 40
    amplitude_kg_s: float = 0.0  # fuel PRBS half-height (kind "prbs"), kg/s


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What fixes the kernel's shapes and the scoring protocol (static)."""

    n_samples: int = 2070
    dt: float = 0.1  # s
    warmup: int = 50  # samples not scored at the start
    grace: int = 50  # fault-free samples after a fault not scored as false alarms
    seed: int = 0  # base seed: scenario seed s uses fold_in(key(seed), s)
    noise: float = 0.002  # relative sensor-noise std (the same for every scenario)
    staircase: bool = False  # every schedule is a staircase (else RAS/PRBS)
    roc_scales: tuple[float, ...] = ROC_SCALES
    integrator: mj.Integrator = mj.Integrator()
    rollout: str = "batched"  # "batched": simulate_closed_loop_batch; "vmap": run_scenario
    block_size: int = 128  # batched rollout: scenarios integrated together
    options: mj.ModelOptions = mj.ModelOptions()  # the plant's (`[engine]`; the detector's
    # model is the one it was trained with), and its sensors: ((lag_s,)*4, (resolution,)*4)
    sensors: tuple = NO_SENSORS
    # the online adaptation of the detector on each engine (`fdi.diagnose_adaptive`):
    # (forgetting, hold_off, learn, p0, features) of an `fdi.Adaptation`, or None (off)
    adapt: tuple | None = None

    def __post_init__(self):
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"rollout must be one of {ROLLOUTS}, got {self.rollout!r}")


class ScenarioGrid(eqx.Module):
    """S scenarios, one value per scenario in every field (leading axis S).

    **Fields:** `fault` (index into `FAULT_NAMES`), `magnitude` (signed fraction),
    `k_on`, `k_off` (fault window [k_on, k_off) in samples), `seed` (realisation index),
    `schedule_id`, the schedule's `low_deg`, `high_deg`, `hold_min`, `hold_max` (samples)
    and `amplitude` (fuel PRBS, kg/s), `noise` (relative sensor-noise std), `valid`
    (False for padding); `engine`: the plant's dispersed `EngineParams` fields
    ({name: (S, ...)}, `fdi._sweep_engine`), or None (every plant is the nominal engine).
    """

    fault: Int[Array, " S"]
    magnitude: Float[Array, " S"]
    k_on: Int[Array, " S"]
    k_off: Int[Array, " S"]
    seed: Int[Array, " S"]
    schedule_id: Int[Array, " S"]
    low_deg: Float[Array, " S"]
    high_deg: Float[Array, " S"]
    hold_min: Int[Array, " S"]
    hold_max: Int[Array, " S"]
    amplitude: Float[Array, " S"]
    noise: Float[Array, " S"]
    valid: Bool[Array, " S"]
    engine: dict | None = None

    @property
    def size(self) -> int:
        return int(np.shape(self.fault)[0])


def make_grid(faults: Sequence[FaultAxis], schedules: Sequence[ScheduleAxis], n_seeds: int,
              spec: SweepSpec, engine: EngineSpec | None = None) -> ScenarioGrid:
    """The full grid as NumPy arrays, in the order fault entry → magnitude → onset →
    schedule → seed (seed fastest). Onsets and durations are resolved to whole samples
    (round(t / dt)); the window is cut at the end of the run. With an `engine` that
    disperses parameters, scenario i's plant is drawn from `spec.seed` and i
    (`fdi._sweep_engine.draw_engines`); its options must be `spec.options`."""
    if engine is not None and (engine.options, engine.sensors) != (spec.options,
                                                                    spec.sensors):
        raise ValueError("`spec.options` and `spec.sensors` must be the engine's")
    if spec.staircase != all(s.kind == "staircase" for s in schedules):
        raise ValueError("`spec.staircase` must be True exactly when every schedule is a "
                         "staircase")
    n_sched, n_seeds = len(schedules), int(n_seeds)
    sched = {k: np.asarray([getattr(sc, k) for sc in schedules]) for k in
             ("low_deg", "high_deg", "hold_min_samples", "hold_max_samples")}
    amp = np.asarray([sc.amplitude_kg_s if sc.kind == "prbs" else 0.0 for sc in schedules])
    parts = []
    for fa in faults:  # one block per entry: magnitude x onset x schedule x seed
        mags = np.asarray(fa.magnitudes, np.float64)
        k_on = np.asarray([int(round(on / spec.dt)) for on in fa.onsets_s], np.int64)
        k_off = (np.full_like(k_on, spec.n_samples) if math.isinf(fa.duration_s) else
                 np.minimum(spec.n_samples, k_on + int(round(fa.duration_s / spec.dt))))
        shape = (len(mags), len(k_on), n_sched, n_seeds)
        if 0 in shape:
            continue
        m, o, j, s = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]),
                                 np.arange(shape[2]), np.arange(shape[3]), indexing="ij")
        m, o, j, s = m.ravel(), o.ravel(), j.ravel(), s.ravel()
        parts.append(dict(
            fault=np.full(m.size, mj.fault_index(fa.name)), magnitude=mags[m],
            k_on=k_on[o], k_off=k_off[o], seed=s, schedule_id=j,
            low_deg=sched["low_deg"][j], high_deg=sched["high_deg"][j],
            hold_min=sched["hold_min_samples"][j], hold_max=sched["hold_max_samples"][j],
            amplitude=amp[j]))
    if not parts:
        raise ValueError("the sweep grid is empty")
    col = lambda k, dt: np.concatenate([p[k] for p in parts]).astype(dt)
    ints = ("fault", "k_on", "k_off", "seed", "schedule_id", "hold_min", "hold_max")
    fields = {k: col(k, np.int32 if k in ints else np.float64) for k in parts[0]}
    n = fields["fault"].size
    plants = None if engine is None else draw_engines(engine, spec.seed, np.arange(n))
    return ScenarioGrid(**fields, noise=np.full(n, float(spec.noise)), valid=np.ones(n, bool),
                        engine=plants)


def take(grid: ScenarioGrid, index: np.ndarray) -> ScenarioGrid:
    """The scenarios `index` of a NumPy grid (fancy indexing on every field)."""
    return jax.tree.map(lambda x: np.asarray(x)[index], grid)


def pad_chunk(grid: ScenarioGrid, start: int, size: int) -> tuple[ScenarioGrid, int]:
    """Scenarios [start, start + size) of `grid`, padded to `size` with copies of the last
    real one marked `valid=False`. **Returns:** `(chunk, n_real)`."""
    stop = min(start + size, grid.size)
    idx = np.arange(start, start + size)
    idx = np.minimum(idx, stop - 1)
    chunk = take(grid, idx)
    valid = np.arange(size) < stop - start
    return eqx.tree_at(lambda g: g.valid, chunk, valid), stop - start


# ------------------------------------------------------------------------------ the kernel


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
    `spec.options`)."""
    dtype = jnp.result_type(params.p_a)
    params = plant_params(params, sc.engine)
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
                                       sensors=sensor_options(spec.sensors))
    schedule = dict(low_deg=sc.low_deg.astype(dtype), high_deg=sc.high_deg.astype(dtype),
                    hold_min_samples=sc.hold_min, hold_max_samples=sc.hold_max)
    return run_scenario(params, controller, key, faults, sc.amplitude.astype(dtype),
                        jnp.asarray(spec.noise, dtype), n_samples=spec.n_samples, dt=spec.dt,
                        schedule=schedule, integrator=spec.integrator)


def simulate_chunk(params, controller, chunk: ScenarioGrid, spec: SweepSpec,
                   mesh=None) -> mj.Trajectory:
    """The rollouts of a chunk (leading axis C): `vmap` of `simulate_one`, or the
    structure-of-arrays `simulate_closed_loop_batch` (same scenarios, same time grid and
    RK4 steps; equal to rounding), sharded over `mesh` by its `shard_map`."""
    if spec.rollout == "vmap":
        return jax.vmap(lambda sc: simulate_one(params, controller, sc, spec))(chunk)
    from mvem_jax._batched import simulate_closed_loop_batch

    P = jax.sharding.PartitionSpec
    dtype = jnp.result_type(params.p_a)
    throttle, offset, faults, k_noise = _per_device(
        jax.vmap(lambda sc: scenario_inputs(sc, spec, dtype)), mesh, (P("scenario"),))(chunk)
    # Not inside a shard_map of ours: its steady-state Newton solve does not accept the
    # per-device shapes there (see `mvem_jax._batched`); it shards its own rollout.
    return simulate_closed_loop_batch(
        plant_params(params, chunk.engine), controller, throttle, fuel_offset_kg_s=offset,
        dt=spec.dt, faults=faults, noise=jnp.asarray(spec.noise, dtype), key=k_noise,
        options=spec.options, sensors=sensor_options(spec.sensors),
        integrator=spec.integrator, record="outputs",
        block_size=spec.block_size, mesh=mesh)


def _finite(*xs) -> Bool[Array, ""]:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def score_one(det: Detector, traj: mj.Trajectory, sc: ScenarioGrid,
              spec: SweepSpec) -> ScenarioResult:
    """Diagnose one rollout and score it (docs/scoring.md, protocol of the module docstring)."""
    n, W, G, dt = spec.n_samples, spec.warmup, spec.grace, spec.dt
    u, y = inputs_of(traj), traj.y_meas
    sim_ok = traj.ok & _finite(u, y)
    # A failed rollout may hold NaN/inf: the detector checks its inputs with eqx.error_if,
    # which would abort the whole chunk, so it sees zeros there (its result is discarded).
    u = jnp.where(jnp.isfinite(u), u, 0.0)
    y = jnp.where(jnp.isfinite(y), y, 0.0)
    d = (diagnose(det, u, y) if spec.adapt is None
         else diagnose_adaptive(det, Adaptation(*spec.adapt), u, y))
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


def sweep_kernel(det: Detector, params, controller, chunk: ScenarioGrid, *,
                 spec: SweepSpec, mesh=None) -> ScenarioResult:
    """Simulate, diagnose and score every scenario of `chunk` (jit it).

    With a `mesh`, the schedules and the scoring run per device under `shard_map` (each
    device its slice; scenarios never communicate). Left to the SPMD partitioner, the
    `eqx.error_if` checks of the detector (a conditional pinned to one device) pulled the
    scoring onto one device, and two devices ran slower than one."""
    P = jax.sharding.PartitionSpec
    trajs = simulate_chunk(params, controller, chunk, spec, mesh)
    score = jax.vmap(lambda d, tr, sc: score_one(d, tr, sc, spec), in_axes=(None, 0, 0))
    return _per_device(score, mesh, (P(), P("scenario"), P("scenario")))(det, trajs, chunk)


# ------------------------------------------------------------------------------ the driver


@dataclasses.dataclass
class SweepRun:
    """What `run_sweep` returns: per-scenario results of this process's chunks."""

    index: np.ndarray  # (R,) scenario indices into the grid, ascending
    results: dict[str, np.ndarray]  # ScenarioResult fields, leading axis R
    chunk: int  # padded chunk size
    n_chunks: int  # of the whole grid
    chunks: list[int]  # this process's chunk indices
    n_devices: int
    compile_s: float
    run_s: float  # wall time of the chunk loop (after compile)
    n_run: int = 0  # scenarios run (also when a sink took their results)

    @property
    def scenarios_per_s(self) -> float:
        return self.n_run / self.run_s if self.run_s > 0 else math.nan


_COMPILED: dict = {}  # (spec, devices, chunk, shapes of the constants and of a chunk) ->
# executable


class SweepKernel:
    """`sweep_kernel` compiled once for one chunk shape on one mesh; executables are kept
    per process (a second sweep of the same shapes does not compile again)."""

    def __init__(self, det, params, controller, spec: SweepSpec, chunk: int, devices=None,
                 multiple: int = 1):
        self.mesh = local_mesh(devices)
        self.n_devices = self.mesh.devices.size
        self.chunk = padded_chunk_size(chunk, self.n_devices, multiple)
        P = jax.sharding.PartitionSpec
        self.sharded = jax.sharding.NamedSharding(self.mesh, P("scenario"))
        rep = jax.sharding.NamedSharding(self.mesh, P())
        self.consts = jax.device_put((det, params, controller), rep)
        self.spec = spec
        fn = functools.partial(sweep_kernel, spec=spec,
                               mesh=self.mesh if self.n_devices > 1 else None)
        self._fn = jax.jit(fn, in_shardings=(rep, rep, rep, self.sharded),
                           out_shardings=self.sharded)
        leaves, treedef = jax.tree_util.tree_flatten(self.consts)
        self._key = (spec, tuple(self.mesh.devices.flat), self.chunk, treedef,
                     tuple((x.shape, str(x.dtype)) for x in leaves))
        self._compiled, self._compiled_key = None, None
        self.compile_s, self.cached = math.nan, False  # set by `compile`

    def put(self, chunk: ScenarioGrid) -> ScenarioGrid:
        return jax.device_put(chunk, self.sharded)

    def compile(self, example: ScenarioGrid):
        """The executable for chunks shaped like `example` (its fields, and the plants'
        dispersed fields when it carries them), compiled once per process."""
        leaves, treedef = jax.tree_util.tree_flatten(example)
        key = (*self._key, treedef, tuple((np.shape(x), str(np.asarray(x).dtype))
                                          for x in leaves))
        if key != self._compiled_key:
            hit = _COMPILED.get(key)
            self.cached = hit is not None
            if hit is None:
                t = time.perf_counter()
                hit = self._fn.lower(*self.consts, self.put(example)).compile()
                self.compile_s = time.perf_counter() - t
                _COMPILED[key] = hit
            else:
                self.compile_s = 0.0
            self._compiled, self._compiled_key = hit, key
        return self._compiled

    def __call__(self, chunk: ScenarioGrid) -> ScenarioResult:
        return self.compile(chunk)(*self.consts, self.put(chunk))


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
    """`n` rows of zeros in `result_schema`'s layout (a process with no chunk this round)."""
    return {k: np.zeros((n, *shape), dt) for k, (shape, dt) in result_schema(spec).items()}


def iter_chunks(kern: SweepKernel, grid: ScenarioGrid, chunks: Sequence[int], spec: SweepSpec,
                ahead: bool = True):
    """Run the chunks `chunks` of `grid` (chunk i = scenarios [i·C, (i+1)·C)) and yield
    `(i, results)` as each finishes, `results` a `to_host` dict of its real rows. With
    `ahead`, chunk i+1 is dispatched before chunk i's results are fetched (the device is
    never idle between chunks)."""
    size = kern.chunk
    pending = None
    for i in chunks:
        c, n_real = pad_chunk(grid, i * size, size)
        res = kern(c)
        if not ahead:
            yield i, to_host(res, spec, n_real)
            continue
        if pending is not None:
            yield pending[0], to_host(pending[2], spec, pending[1])
        pending = (i, n_real, res)
    if pending is not None:
        yield pending[0], to_host(pending[2], spec, pending[1])


def run_sweep(det: Detector, params, controller, grid: ScenarioGrid, spec: SweepSpec, *,
              chunk: int = 1024, devices=None, process_id: int = 0, num_processes: int = 1,
              progress: bool = True, kernel: SweepKernel | None = None,
              chunk_multiple: int = 1, chunks: Sequence[int] | None = None,
              sink=None) -> SweepRun:
    """Run this process's share of `grid` chunk by chunk.

    **Arguments:**

    - `det`, `params`, `controller`: the detector, the engine and its ECU.
    - `grid`: a NumPy `ScenarioGrid` (`make_grid`).
    - `spec`: the static `SweepSpec`.
    - `chunk`: scenarios per compiled call (rounded up to a multiple of the devices).
    - `devices`: the devices to shard over (default: all local devices).
    - `process_id`, `num_processes`: this process's share (chunk i → process i % P).
    - `progress`: a tqdm bar over scenarios with the rate and an ETA.
    - `kernel`: a `SweepKernel` to reuse (else one is built and compiled).
    - `chunk_multiple`: the chunk is also a multiple of this (multi-process runs: the
      least common multiple of the processes' device counts).
    - `chunks`: the chunk indices to run (default: this process's share of all of them).
    - `sink`: `sink(i, results)` is called with each finished chunk's `to_host` results,
      which are then not kept (bounded memory: `SweepRun.index` and `.results` are empty).

    **Returns:** a `SweepRun`.
    """
    kern = kernel or SweepKernel(det, params, controller, spec, chunk, devices,
                                 chunk_multiple)
    size = kern.chunk
    n_chunks = -(-grid.size // size)
    mine = list(my_chunks(n_chunks, process_id, num_processes) if chunks is None else chunks)
    if mine:
        kern.compile(pad_chunk(grid, mine[0] * size, size)[0])
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(min(size, grid.size - i * size) for i in mine), unit="scen",
                   desc=f"sweep (process {process_id})" if num_processes > 1 else "sweep",
                   dynamic_ncols=True)
    index, parts = [], []
    t0 = time.perf_counter()
    n_done = 0
    for i, res in iter_chunks(kern, grid, mine, spec):
        n_real = len(res["ok"])
        n_done += n_real
        if sink is not None:
            sink(i, res)
        else:
            parts.append(res)
            index.append(np.arange(i * size, i * size + n_real))
        if bar is not None:
            bar.update(n_real)
    run_s = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    if parts:
        results = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        idx = np.concatenate(index)
    else:
        results, idx = {}, np.zeros(0, np.int64)
    return SweepRun(idx, results, size, n_chunks, mine, kern.n_devices, kern.compile_s, run_s,
                    n_done)


