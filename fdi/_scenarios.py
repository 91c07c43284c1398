"""Closed-loop engine scenarios for FDI: the paper's fault schedule (Table 4), single-fault
sets for the classifier (section 5.4), and one batched, compiled runner.

A scenario is data: a PRNG key (throttle realisation and sensor noise), a `FaultSet`, a
PRBS amplitude on the fuel (0 = plain RAS throttle) and a noise level. `run_scenarios`
`vmap`s `mvem_jax.simulate_closed_loop` over a batch of them in one compiled call.
"""

from __future__ import annotations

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
    """A batch (leading axis) of fault sets (stacked on the host: one transfer per field)."""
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
                 integrator: mj.Integrator = mj.Integrator()) -> mj.Trajectory:
    """One closed-loop scenario: RAS throttle (bounds in `schedule`) plus a PRBS of
    `prbs_amplitude` on the fuel, sensor noise `noise`."""
    k_sched, k_noise = jax.random.split(key)
    sched = mj.make_schedule("prbs", k_sched, n_samples, amplitude_kg_s=prbs_amplitude,
                             **(schedule or {}))
    return mj.simulate_closed_loop(params, controller, sched.throttle_deg,
                                   fuel_offset_kg_s=sched.fuel_offset_kg_s, dt=dt,
                                   faults=faults, noise=noise, key=k_noise,
                                   integrator=integrator)


@eqx.filter_jit
def run_scenarios(params, controller, batch: ScenarioBatch, *, n_samples: int, dt: float,
                  schedule: dict | None = None,
                  integrator: mj.Integrator = mj.Integrator()) -> mj.Trajectory:
    """All scenarios of `batch` in one compiled, vmapped call (leading axis B)."""
    return jax.vmap(lambda k, f, a, z: run_scenario(
        params, controller, k, f, a, z, n_samples=n_samples, dt=dt, schedule=schedule,
        integrator=integrator))(batch.keys, batch.faults, batch.prbs_amplitude, batch.noise)


def _draw_inputs(key, faults, prbs_amplitude, *, n_samples: int, schedule: dict | None):
    # exactly as `run_scenario` draws them: the key splits into (schedule, noise)
    k_sched, k_noise = jax.random.split(key)
    sched = mj.make_schedule("prbs", k_sched, n_samples, amplitude_kg_s=prbs_amplitude,
                             **(schedule or {}))
    return sched.throttle_deg, sched.fuel_offset_kg_s, k_noise


@eqx.filter_jit
def run_scenarios_batched(params, controller, batch: ScenarioBatch, *, n_samples: int,
                          dt: float, noise: float, schedule: dict | None = None,
                          integrator: mj.Integrator = mj.Integrator(),
                          options: mj.ModelOptions = mj.ModelOptions()) -> mj.Trajectory:
    """`run_scenarios` on the structure-of-arrays kernel `mvem_jax.simulate_closed_loop_batch`
    (the same scenarios, equal to rounding, several times faster on a CPU).

    The kernel shares one noise level over the batch: `noise` (relative std) replaces
    `batch.noise`. The noise-free outputs of every scenario are in `y_true`.
    `params` may carry a leading batch axis on its fields (one engine per scenario,
    `mvem_jax.sample_fleet`); `options` selects the model's structure.
    `integrator` must be the fast path (the default)."""
    throttle, offset, k_noise = jax.vmap(
        lambda k, f, a: _draw_inputs(k, f, a, n_samples=n_samples, schedule=schedule))(
        batch.keys, batch.faults, batch.prbs_amplitude)
    return mj.simulate_closed_loop_batch(params, controller, throttle, fuel_offset_kg_s=offset,
                                         dt=dt, faults=batch.faults, noise=noise, key=k_noise,
                                         integrator=integrator, options=options,
                                         record="outputs")


def inputs_of(traj: mj.Trajectory) -> jax.Array:
    """The model inputs (throttle [deg], fuel command [kg/s]) stacked on the last axis."""
    return jnp.stack([traj.throttle_deg, traj.fuel_kg_s], axis=-1)
