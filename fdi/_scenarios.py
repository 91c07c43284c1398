"""Closed-loop engine scenarios for FDI: the paper's fault schedule (Table 4), single-fault
sets for the classifier (section 5.4), and one batched, compiled runner.

A scenario is data: a PRNG key (throttle realisation and sensor noise), a `FaultSet`, a
PRBS amplitude on the fuel (0 = plain RAS throttle) and a noise level. `run_scenarios`
`vmap`s `mvem_jax.simulate_closed_loop` over a batch of them in one compiled call.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mvem_jax as mj

TABLE4_ONSETS: tuple[tuple[str, int], ...] = (
    ("speed_sensor", 250),
    ("pressure_sensor", 550),
    ("temperature_sensor", 850),
    ("afr_sensor", 1150),
    ("air_leak", 1450),
    ("injector", 1750),
)
"""The paper's Table 4 as (fault, first faulty sample, 0-based); each window is 50
samples: samples 251–300 (1-based) are 0-based 250–299."""
TABLE4_SAMPLES = 2070
TABLE4_WINDOW = 50


def _window(k_on: int, k_off: float, dt: float) -> tuple[float, float]:
    # Half a sample early, so the window resolves to samples k_on..k_off-1 whatever the
    # rounding of k·dt.
    return (k_on - 0.5) * dt, (k_off - 0.5) * dt


def table4_faults(dt: float = 0.1, magnitudes: dict[str, float] | None = None,
                  window: int = TABLE4_WINDOW, dtype=None, onset_shift: int = 0) -> mj.FaultSet:
    """The paper's test schedule (Table 4) at sample period `dt`, magnitudes of Table 3
    unless given; `onset_shift` (samples, |shift| < 250) moves every onset (unseen onsets)."""
    if not isinstance(onset_shift, int) or not -250 < onset_shift < 250:
        raise ValueError(f"onset_shift must be an integer in (-250, 250), got {onset_shift!r}")
    mags = dict(mj.PAPER_MAGNITUDES, **(magnitudes or {}))
    return mj.make_faults({name: (mags[name], *_window(k + onset_shift,
                                                       k + onset_shift + window, dt))
                           for name, k in TABLE4_ONSETS}, dtype=dtype)


def single_fault(name: str | None, onset_sample: int, dt: float = 0.1,
                 magnitude: float | None = None, dtype=None) -> mj.FaultSet:
    """One fault from `onset_sample` to the end of the run (`None`: healthy)."""
    if name is None or name == "no_fault":
        return mj.no_faults(dtype)
    mag = mj.PAPER_MAGNITUDES[name] if magnitude is None else magnitude
    return mj.make_faults({name: (mag, (onset_sample - 0.5) * dt, np.inf)}, dtype=dtype)


def stack_faults(faults: Sequence[mj.FaultSet]) -> mj.FaultSet:
    """A batch (leading axis) of fault sets (stacked on the host: one transfer per field);
    when one carries the intermittent/offset/stuck fields, every one does (`filled`)."""
    if any(f.shaped for f in faults):
        faults = [f.filled() for f in faults]
    return jax.tree.map(lambda *x: jnp.asarray(np.stack([np.asarray(a) for a in x])), *faults)


class ScenarioBatch(eqx.Module):
    """A batch of B scenarios (leading axis B on every field)."""

    keys: jax.Array  # PRNG keys: throttle realisation and noise
    faults: mj.FaultSet
    prbs_amplitude: jax.Array  # kg/s on the fuel; 0 = plain RAS
    noise: jax.Array  # relative sensor-noise std


def make_batch(seeds: Sequence[int], faults: Sequence[mj.FaultSet], prbs_amplitude,
               noise, dtype=None) -> ScenarioBatch:
    """Scenario batch from integer seeds (one key per seed) and per-scenario values."""
    b = len(seeds)
    if len(faults) != b:
        raise ValueError(f"got {b} seeds but {len(faults)} fault sets")
    keys = jax.vmap(jax.random.key)(jnp.asarray([int(s) for s in seeds]))
    amp = jnp.broadcast_to(jnp.asarray(prbs_amplitude, dtype), (b,))
    nz = jnp.broadcast_to(jnp.asarray(noise, dtype), (b,))
    return ScenarioBatch(keys, stack_faults(faults), amp, nz)


def run_scenario(params, controller, key, faults, prbs_amplitude, noise, *, n_samples: int,
                 dt: float, schedule: dict | None = None,
                 integrator: mj.Integrator = mj.Integrator(),
                 plant: mj.Plant | None = None) -> mj.Trajectory:
    """One closed-loop scenario: RAS throttle (bounds in `schedule`) plus a PRBS of
    `prbs_amplitude` on the fuel, sensor noise `noise`, on the plant `plant`
    (`mvem_jax.make_plant`; None: the model). A plant's dispersion is not drawn here:
    the engine is `params`."""
    k_sched, k_noise = jax.random.split(key)
    sched = mj.make_schedule("prbs", k_sched, n_samples, amplitude_kg_s=prbs_amplitude,
                             **(schedule or {}))
    return mj.simulate_closed_loop(params, controller, sched.throttle_deg,
                                   fuel_offset_kg_s=sched.fuel_offset_kg_s, dt=dt,
                                   faults=faults, noise=noise, key=k_noise,
                                   integrator=integrator, plant=plant)


class _StaticPlant:
    """A concrete `Plant` as a static (hashed) argument of a compiled runner, so that the
    simulators see its values and switch on only the departures it has (a traced plant
    runs them all). Equal by value."""

    def __init__(self, plant: mj.Plant):
        self.plant = plant
        self._key = (plant.dispersion, *((n, np.shape(x), str(np.asarray(x).dtype),
                                          np.asarray(x).tobytes())
                                         for n, x in _plant_arrays(plant)))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _StaticPlant) and self._key == other._key


def _plant_arrays(plant):
    return [(f.name, getattr(plant, f.name)) for f in dataclasses.fields(plant)
            if f.name != "dispersion"]


def _static_plant(plant):
    """`plant` for a compiled runner: None for None, a concrete one static
    (`_StaticPlant`), a traced one as it is."""
    if plant is None:
        return None
    if not isinstance(plant, mj.Plant):
        raise TypeError(f"plant must be a Plant (mvem_jax.make_plant) or None, got "
                        f"{type(plant).__name__}")
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(plant)):
        return plant
    return _StaticPlant(plant)


def _unwrap(plant):
    return plant.plant if isinstance(plant, _StaticPlant) else plant


def run_scenarios(params, controller, batch: ScenarioBatch, *, n_samples: int, dt: float,
                  schedule: dict | None = None, integrator: mj.Integrator = mj.Integrator(),
                  plant: mj.Plant | None = None) -> mj.Trajectory:
    """All scenarios of `batch` in one compiled, vmapped call (leading axis B), on the
    plant `plant` (shared by the batch; None: the model)."""
    return _run_scenarios(params, controller, batch, n_samples=n_samples, dt=dt,
                          schedule=schedule, integrator=integrator,
                          plant=_static_plant(plant))


@eqx.filter_jit
def _run_scenarios(params, controller, batch, *, n_samples, dt, schedule, integrator, plant):
    plant = _unwrap(plant)
    return jax.vmap(lambda k, f, a, z: run_scenario(
        params, controller, k, f, a, z, n_samples=n_samples, dt=dt, schedule=schedule,
        integrator=integrator, plant=plant))(batch.keys, batch.faults, batch.prbs_amplitude,
                                             batch.noise)


def _draw_inputs(key, faults, prbs_amplitude, *, n_samples: int, schedule: dict | None):
    # exactly as `run_scenario` draws them: the key splits into (schedule, noise)
    k_sched, k_noise = jax.random.split(key)
    sched = mj.make_schedule("prbs", k_sched, n_samples, amplitude_kg_s=prbs_amplitude,
                             **(schedule or {}))
    return sched.throttle_deg, sched.fuel_offset_kg_s, k_noise


def run_scenarios_batched(params, controller, batch: ScenarioBatch, *, n_samples: int,
                          dt: float, noise: float, schedule: dict | None = None,
                          integrator: mj.Integrator = mj.Integrator(),
                          options: mj.ModelOptions = mj.ModelOptions(),
                          plant: mj.Plant | None = None) -> mj.Trajectory:
    """`run_scenarios` on the structure-of-arrays kernel `mvem_jax.simulate_closed_loop_batch`
    (the same scenarios, equal to rounding, several times faster on a CPU).

    The kernel shares one noise level over the batch: `noise` (relative std) replaces
    `batch.noise`. The noise-free outputs of every scenario are in `y_true`.
    `params` may carry a leading batch axis on its fields (one engine per scenario,
    `mvem_jax.sample_fleet`); `options` selects the model's structure; `plant` (a
    `mvem_jax.Plant`, shared, or with a leading batch axis, `mvem_jax.stack_plants`) the
    plant's departures from the model (its dispersion is not drawn here: the engines are
    `params`). `integrator` must be the fast path (the default)."""
    return _run_batched(params, controller, batch, n_samples=n_samples, dt=dt, noise=noise,
                        schedule=schedule, integrator=integrator, options=options,
                        plant=_static_plant(plant))


@eqx.filter_jit
def _run_batched(params, controller, batch, *, n_samples, dt, noise, schedule, integrator,
                 options, plant):
    throttle, offset, k_noise = jax.vmap(
        lambda k, f, a: _draw_inputs(k, f, a, n_samples=n_samples, schedule=schedule))(
        batch.keys, batch.faults, batch.prbs_amplitude)
    return mj.simulate_closed_loop_batch(params, controller, throttle, fuel_offset_kg_s=offset,
                                         dt=dt, faults=batch.faults, noise=noise, key=k_noise,
                                         integrator=integrator, options=options,
                                         record="outputs", plant=_unwrap(plant))


def inputs_of(traj: mj.Trajectory) -> jax.Array:
    """The model inputs (throttle [deg], fuel command [kg/s]) stacked on the last axis."""
    return jnp.stack([traj.throttle_deg, traj.fuel_kg_s], axis=-1)
