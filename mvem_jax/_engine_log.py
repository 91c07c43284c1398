"""Logs of engines that are not the model, in the dataset format of `mvem-fdi simulate`.

`mismatched_engine_log` runs one closed-loop record of a `Plant` (default the
`"mismatched"` preset: an engine drawn a few percent off the model, Hendricks' fuel-film
map, a slower EGO sensor and AR(1) coloured noise) under the *nominal* ECU (the
feed-forward table calibrated on the model, the paper's PID): a fault-free commissioning
stretch first, then one of the six faults, at the paper's magnitude, half of it, or a
given one, to the end of the log. The throttle is the detector's excitation (a random
amplitude sequence with a PRBS on the fuel, `make_schedule("prbs")`).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from ._closed_loop import default_controller, simulate_closed_loop
from ._faults import FAULT_NAMES, PAPER_MAGNITUDES, make_faults
from ._params import PARAM_NAMES, EngineParams
from ._plant import Plant, make_plant, parse_plant_names
from ._trajectory import Trajectory

MAGNITUDES = ("paper", "half")
# key streams of a log: fold_in(key(seed), tag)
ENGINE_TAG, SCHEDULE_TAG, NOISE_TAG = 0x656E67, 0x736368, 0x6E6F69


def _magnitude(fault: str, magnitude) -> float:
    if isinstance(magnitude, str):
        if magnitude not in MAGNITUDES:
            raise ValueError(f"magnitude={magnitude!r} is not one of {MAGNITUDES} or a number")
        return PAPER_MAGNITUDES[fault] * (1.0 if magnitude == "paper" else 0.5)
    if isinstance(magnitude, bool) or not isinstance(magnitude, int | float):
        raise ValueError(f"magnitude must be one of {MAGNITUDES} or a signed fraction, got "
                         f"{magnitude!r}")
    return float(magnitude)


def mismatched_engine_log(
    fault: str | None = None,
    *,
    magnitude: str | float = "paper",
    seed: int = 0,
    plant: str | Plant = "mismatched",
    commission_s: float = 60.0,
    onset_s: float | None = None,
    duration_s: float = 150.0,
    dt: float = 0.1,
    noise: float = 0.002,
    prbs_amplitude_kg_s: float = 5e-5,
    base: EngineParams | None = None,
    out=None,
) -> tuple[Trajectory, dict]:
    """One log of an engine that is not the model (module docstring).

    **Arguments:**
    - `fault`: one of `FAULT_NAMES`, or `None` (a fault-free log).
    - `magnitude`: `"paper"` (`PAPER_MAGNITUDES`), `"half"` or a signed fraction.
    - `seed`: int ≥ 0; the engine, the schedule and the noise come from
      `fold_in(key(seed), tag)` with one tag each, so they are drawn independently.
    - `plant`: preset name(s) (`make_plant`, e.g. `"mismatched"` or
      `"mismatched,adiabatic"`) or a `Plant`; its dispersion draws the engine around
      `base` (default `EngineParams()`).
    - `commission_s` [s] ≥ 0: the fault-free start (the user's commissioning).
    - `onset_s` [s]: the fault's onset, ≥ `commission_s` and < `duration_s` (default
      `commission_s` + 30 s, so the log has fault-free samples after the commissioning).
    - `duration_s` [s], `dt` [s]: the log's length and sample period.
    - `noise`: relative sensor-noise level (std), coloured by the plant.
    - `prbs_amplitude_kg_s` [kg/s]: the PRBS on the fuel command.
    - `out`: a `.csv` or `.npz` path: the log is written there with its side-car
      (`write_dataset`), or `None`.

    **Returns:** `(trajectory, meta)`; `meta` is the side-car's content (plant, engine,
    fault, onset, seeds). A failed simulation is a `RuntimeError`.
    """
    if fault is not None and fault not in FAULT_NAMES:
        raise ValueError(f"fault={fault!r} is not one of {FAULT_NAMES} or None")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    for name, v in (("commission_s", commission_s), ("duration_s", duration_s), ("dt", dt)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a finite number >= 0 [s], got {v!r}")
    n = int(round(duration_s / dt))
    if dt <= 0 or n < 2:
        raise ValueError(f"duration_s={duration_s} and dt={dt} give {n} samples; need >= 2")
    onset = commission_s + 30.0 if onset_s is None else float(onset_s)
    if fault is not None and not commission_s <= onset < duration_s:
        raise ValueError(f"onset_s must be in [commission_s, duration_s) = [{commission_s}, "
                         f"{duration_s}) s, got {onset}")
    if isinstance(plant, Plant):
        plant_obj, names = plant, None
    else:
        names = parse_plant_names(plant)
        plant_obj = make_plant(names)
    base = EngineParams() if base is None else base
    root = jax.random.key(seed)
    engine = base
    if plant_obj.dispersion:
        engine = plant_obj.sample_engine(jax.random.fold_in(root, ENGINE_TAG), base)
    from ._schedules import make_schedule

    sched = make_schedule("prbs", jax.random.fold_in(root, SCHEDULE_TAG), n,
                          amplitude_kg_s=prbs_amplitude_kg_s)
    spec, mag = {}, None
    if fault is not None:
        mag = _magnitude(fault, magnitude)
        spec = {fault: (mag, onset, math.inf)}
    traj = simulate_closed_loop(engine, default_controller(base), sched, dt=dt,
                                faults=make_faults(spec), noise=noise,
                                key=jax.random.fold_in(root, NOISE_TAG),
                                plant=plant_obj)
    if not bool(traj.ok):
        raise RuntimeError("mismatched_engine_log: the simulation failed (solver failure or "
                           "non-finite values)")
    from . import __version__

    dispersed = [name for name, _ in plant_obj.dispersion]
    meta = {
        "version": __version__, "generator": "mvem_jax.mismatched_engine_log",
        "seed": seed, "dt": dt, "noise": noise, "samples": n, "loop": "closed",
        "schedule": "prbs", "prbs_amplitude_kg_s": prbs_amplitude_kg_s,
        "ecu": "nominal (the model's feed-forward table, the paper's PID)",
        "plant": {"presets": None if names is None else list(names),
                  "fields": plant_obj.describe()},
        "engine": {p: np.asarray(getattr(engine, p)).tolist() for p in PARAM_NAMES
                   if p in dispersed},
        "commission_s": commission_s,
        "faults": {} if fault is None else {fault: [mag, onset, None]},
        "fault": fault, "onset_s": None if fault is None else onset,
        "x64": bool(jax.config.jax_enable_x64),
    }
    if out is not None:
        from ._io import write_dataset

        write_dataset(out, traj, meta)
    return traj, meta
