"""The grid of a sweep: the axes it is built from (`FaultAxis`, `ScheduleAxis`), the static
`SweepSpec` that fixes the kernel's shapes and the scoring protocol, and the grid itself
(`ScenarioGrid`: one value per scenario in every field), cut into padded chunks."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Bool, Float, Int

import mvem_jax as mj

from ._engine import NO_SENSORS, EngineSpec, draw_engines

SCHEDULE_KINDS = ("staircase", "ras", "prbs")
ROLLOUTS = ("batched", "vmap")
STAIRCASE_STEP_DEG = 5.0  # the paper's staircase (section 4.2): 5-deg steps

ROC_SCALES: tuple[float, ...] = (0.0, *(10.0 ** (k / 20.0) for k in range(-20, 41)), math.inf)
"""Band scale factors α of the ROC grid: 0, 10^-1 … 10^2 (20 per decade, α = 1 exactly),
∞."""


@dataclasses.dataclass(frozen=True)
class FaultAxis:
    """One fault kind of the grid with its magnitudes, onsets and duration.

    **Fields:**
    - `name`: a name of `mvem_jax.FAULT_NAMES`.
    - `magnitudes`: signed fractions (0 = no fault: a fault-free scenario scored in the
      nominal window of the fault).
    - `onsets_s` [s]: onset times; each becomes the sample round(t / dt).
    - `duration_s` [s]: the fault's duration; `inf` = to the end of the run.
    """

    name: str
    magnitudes: tuple[float, ...]
    onsets_s: tuple[float, ...]
    duration_s: float


@dataclasses.dataclass(frozen=True)
class ScheduleAxis:
    """One throttle schedule: a random amplitude sequence (RAS) between `low_deg` and
    `high_deg` [deg] with holds of `hold_min_samples` to `hold_max_samples`, and for
    `kind="prbs"` a fuel PRBS of half-height `amplitude_kg_s` [kg/s] on top.

    `kind="staircase"` is the paper's staircase: `low_deg` to `high_deg` in 5-deg steps,
    each held `hold_min_samples`, then back down, repeated (seeds vary the noise only).
    """

    kind: str = "ras"
    low_deg: float = 20.0
    high_deg: float = 60.0
    hold_min_samples: int = 10
    hold_max_samples: int = 40
    amplitude_kg_s: float = 0.0

    def __post_init__(self):
        if self.kind not in SCHEDULE_KINDS:
            raise ValueError(f"kind must be one of {SCHEDULE_KINDS}, got {self.kind!r}")


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What fixes the kernel's shapes and the scoring protocol (static: hashed into the
    compiled kernel's key).

    **Fields:**
    - `n_samples`, `dt` [s]: the length and sample time of every scenario.
    - `warmup`: samples not scored at the start; `grace`: fault-free samples after a
      fault not scored as false alarms.
    - `seed`: base seed: scenario seed s draws from `fold_in(key(seed), s)`.
    - `noise`: relative sensor-noise std, the same for every scenario.
    - `staircase`: every schedule is a staircase (else RAS/PRBS).
    - `roc_scales`: the band scale factors of the ROC counts (`ROC_SCALES`).
    - `integrator`: the closed loop's `mvem_jax.Integrator`.
    - `rollout`: `"batched"` (`mvem_jax.simulate_closed_loop_batch`) or `"vmap"` (one
      `run_scenario` per scenario, the reference path).
    - `block_size`: scenarios the batched rollout integrates together.
    - `options`, `sensors`: the plant's `mvem_jax.ModelOptions` and its sensors
      `((lag_s,) * 4, (resolution,) * 4)` (`EngineSpec.options`, `EngineSpec.sensors`);
      the detector keeps the model it was trained with.
    - `plant`: the plant's preset names (`EngineSpec.plant`; `mvem_jax.make_plant`), the
      same for every scenario; their dispersion is the grid's (`make_grid`).
    """

    n_samples: int = 2070
    dt: float = 0.1
    warmup: int = 50
    grace: int = 50
    seed: int = 0
    noise: float = 0.002
    staircase: bool = False
    roc_scales: tuple[float, ...] = ROC_SCALES
    integrator: mj.Integrator = mj.Integrator()
    rollout: str = "batched"
    block_size: int = 128
    options: mj.ModelOptions = mj.ModelOptions()
    sensors: tuple = NO_SENSORS
    plant: tuple[str, ...] = ("nominal",)

    def __post_init__(self):
        if self.rollout not in ROLLOUTS:
            raise ValueError(f"rollout must be one of {ROLLOUTS}, got {self.rollout!r}")
        if isinstance(self.plant, str):
            object.__setattr__(self, "plant", tuple(n.strip() for n in self.plant.split(",")))
        mj.make_plant(self.plant)  # a ValueError names an unknown preset

    def make_plant(self) -> mj.Plant:
        """The scenarios' `mvem_jax.Plant` (its dispersion is drawn into the grid, not
        here)."""
        return mj.make_plant(self.plant)


class ScenarioGrid(eqx.Module):
    """S scenarios, one value per scenario in every field (leading axis S).

    **Fields:** `fault` (index into `mvem_jax.FAULT_NAMES`), `magnitude` (signed
    fraction), `k_on`, `k_off` (fault window [k_on, k_off) in samples), `seed`
    (realisation index), `schedule_id`, the schedule's `low_deg`, `high_deg` [deg],
    `hold_min`, `hold_max` (samples) and `amplitude` (fuel PRBS, kg/s), `noise` (relative
    sensor-noise std), `valid` (False for padding); `engine`: the plant's dispersed
    `EngineParams` fields ({name: (S, ...)}, `draw_engines`), or None (every plant is the
    nominal engine).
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
    """The full grid as NumPy arrays, in the order fault axis → magnitude → onset →
    schedule → seed (seed fastest). Onsets and durations are resolved to whole samples
    (round(t / dt)); the window is cut at the end of the run. With an `engine` that
    disperses parameters, scenario i's plant is drawn from `spec.seed` and i
    (`draw_engines`); its options, sensors and plant must be `spec`'s."""
    if engine is not None and (engine.options, engine.sensors, engine.plant) != (
            spec.options, spec.sensors, spec.plant):
        raise ValueError("`spec.options`, `spec.sensors` and `spec.plant` must be the "
                         "engine's")
    if engine is None and mj.make_plant(spec.plant).dispersion:
        raise ValueError(f"`spec.plant` {','.join(spec.plant)!r} disperses the engines: "
                         "give its `EngineSpec` (`engine`), which draws them")
    if spec.staircase != all(s.kind == "staircase" for s in schedules):
        raise ValueError("`spec.staircase` must be True exactly when every schedule is a "
                         "staircase")
    n_sched, n_seeds = len(schedules), int(n_seeds)
    sched = {k: np.asarray([getattr(sc, k) for sc in schedules]) for k in
             ("low_deg", "high_deg", "hold_min_samples", "hold_max_samples")}
    amp = np.asarray([sc.amplitude_kg_s if sc.kind == "prbs" else 0.0 for sc in schedules])
    parts = []
    for fa in faults:  # one block per axis: magnitude x onset x schedule x seed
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
