"""Plant variants: departures a real engine has and the model does not, per scenario.

A `Plant` is data (an `eqx.Module` of arrays) that `simulate`, `simulate_closed_loop`
and `simulate_closed_loop_batch` take as `plant=`: a fuel-film law on pressure and speed
and the adiabatic manifold (in the vector field, `_plant_physics`), a slower EGO sensor,
coloured noise and drift (in the measurement, `_plant_sensors`), and the parameter
dispersion of a fleet (`sample_fleet`, drawn by `Plant.sample_engines`). `make_plant`
builds one from named presets (`PLANT_PRESETS`), which combine: `"fuel_film_map,slow_ego"`.

`plant=None` and the all-off `Plant()` (the preset `"nominal"`) run the simulators'
model code unchanged, bit for bit; a concrete plant switches on only the steps it uses (a
traced one, under `jit` or `vmap`, runs them all, the unused ones the identity to
rounding).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_throttle, is_traced
from ._params import PARAM_NAMES, EngineParams
from ._plant_physics import (
    DEFAULT_ANCHOR_DEG,
    HENDRICKS_TAU,
    HENDRICKS_X,
    PlantPhysics,
    hendricks_tau,
)
from ._plant_sensors import SensorChain
from ._state import ModelOptions
from ._steady import steady_state

MAX_EGO_DELAY_S = 2.0
"""The longest EGO transport delay a `Plant` may have [s] (it sizes the delay line)."""

# The anchored Hendricks map at 30 deg of the nominal engine (`film_map_coefficients()`;
# literal so that no steady state is solved at import; tests/test_plant.py checks them).
HENDRICKS_FILM_X = (0.7747630537285258, -0.277, -0.055)
HENDRICKS_FILM_TAU = (2.842339790677897, -0.672, 1.68, 0.825, -0.12632621291901763,
                      0.31581553229754405, 1.1790446539108312)


def film_map_coefficients(params: EngineParams | None = None,
                          anchor_deg: float = DEFAULT_ANCHOR_DEG):
    """`(film_x, film_tau)` of the anchored Hendricks map (module docstring): at the
    model's steady state (AFR 14.7) at throttle `anchor_deg` [deg] the map gives the
    model's X(α0) and τ_f (`film_tau` relative: 1 there). Python floats (concrete
    `params`, default the nominal engine)."""
    params = EngineParams() if params is None else params
    check_throttle(anchor_deg, "anchor_deg")
    ss = steady_state(params, anchor_deg, afr=14.7)
    p0, n0 = float(ss.state.p_i), float(ss.state.n)
    x0 = float(params.x_film[0] + params.x_film[1] * anchor_deg)
    film_x = (x0 - HENDRICKS_X[1] * p0 - HENDRICKS_X[2] * n0, HENDRICKS_X[1], HENDRICKS_X[2])
    s = 1.0 / float(hendricks_tau(p0, n0))
    a, b, c, d, e, f, g = HENDRICKS_TAU
    film_tau = (s * a, b, c, d, s * e, s * f, s * g)
    return tuple(float(v) for v in film_x), film_tau


_VEC4 = (4,)
# field -> (default shape, (lo, hi, lo_open, hi_open), unit)
FIELD_RANGES = {
    "film_weight": ((), (0.0, 1.0, False, False), "-"),
    "film_x": ((3,), (None, None, False, False), "-, 1/bar, 1/krpm"),
    "film_tau": ((7,), (None, None, False, False), "-"),
    "adiabatic": ((), (0.0, 1.0, False, False), "bool"),
    "ego_lag_s": ((), (0.0, 10.0, False, False), "s"),
    "ego_delay_s": ((), (0.0, MAX_EGO_DELAY_S, False, False), "s"),
    "noise_ar": (_VEC4, (-1.0, 1.0, True, True), "-"),
    "drift_rate": (_VEC4, (-0.01, 0.01, False, False), "1/s"),
    "drift_rw": (_VEC4, (0.0, 0.1, False, False), "1/sqrt(s)"),
}
ARRAY_FIELDS = tuple(FIELD_RANGES)
SENSOR_FIELDS = ("ego_lag_s", "ego_delay_s", "noise_ar", "drift_rate", "drift_rw")


def _as_float(x):
    x = jnp.asarray(x)
    return x.astype(x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else float)


def _as_bool(x):
    return jnp.asarray(x).astype(bool)


def _fmt(r) -> str:
    lo, hi, lo_open, hi_open = r
    return (f"{'(' if lo_open or lo is None else '['}{'-inf' if lo is None else lo}, "
            f"{'inf' if hi is None else hi}{')' if hi_open or hi is None else ']'}")


class Plant(eqx.Module):
    """An engine that is not the model (default: the model itself, all departures off).

    **Fields** (each of its default shape, or with a leading (B,) axis for a batch of
    plants, `stack_plants`; outputs in `OUTPUT_NAMES` order: speed, pressure,
    temperature, AFR):
    - `film_weight` [-] in [0, 1]: the fuel-film law, 0 the model's X(α) and constant
      τ_f, 1 Hendricks' map on pressure and speed (`_plant_physics`; in between: a blend).
    - `film_x` (3,), `film_tau` (7,): the map's coefficients (default Hendricks'
      regressions anchored at the nominal engine's 30° operating point).
    - `adiabatic` (bool): the adiabatic manifold (`ModelOptions(pressure_form=
      "adiabatic")`) for this plant.
    - `ego_lag_s` [s] in [0, 10], `ego_delay_s` [s] in [0, 2]: a slower EGO sensor, a
      first-order lag and a transport delay on the AFR reading beyond the model's own.
    - `noise_ar` (4,) [-] in (−1, 1): AR(1) coefficient of each output's noise (0: the
      model's i.i.d. noise; the level stays the simulators' `noise`).
    - `drift_rate` (4,) [1/s] in [−0.01, 0.01]: a relative ramp of each reading.
    - `drift_rw` (4,) [1/√s] in [0, 0.1]: a relative random walk of each reading.
    - `dispersion` (static): `((parameter name, relative std), ...)` of the engine's
      parameters (`sample_fleet`): drawn by `sample_engines`, not by the simulators,
      which take the engine they are given.

    The order of the measurement steps: `_plant_sensors` (docs/engine.md, "Plant
    variants"). Concrete values are checked: a `ValueError` names the field and its range.
    """

    film_weight: jax.Array = eqx.field(default=0.0, converter=_as_float)
    film_x: jax.Array = eqx.field(default=HENDRICKS_FILM_X, converter=_as_float)
    film_tau: jax.Array = eqx.field(default=HENDRICKS_FILM_TAU, converter=_as_float)
    adiabatic: jax.Array = eqx.field(default=False, converter=_as_bool)
    ego_lag_s: jax.Array = eqx.field(default=0.0, converter=_as_float)
    ego_delay_s: jax.Array = eqx.field(default=0.0, converter=_as_float)
    noise_ar: jax.Array = eqx.field(default=(0.0,) * 4, converter=_as_float)
    drift_rate: jax.Array = eqx.field(default=(0.0,) * 4, converter=_as_float)
    drift_rw: jax.Array = eqx.field(default=(0.0,) * 4, converter=_as_float)
    dispersion: tuple = eqx.field(default=(), static=True)

    def __check_init__(self):
        for name in ARRAY_FIELDS:
            base, r, unit = FIELD_RANGES[name]
            v = getattr(self, name)
            if v.shape[v.ndim - len(base):] != base or v.ndim > len(base) + 1:
                want = f"{base} or (B, {', '.join(map(str, base))})" if base else "() or (B,)"
                raise ValueError(f"Plant.{name} must have shape {want}, got {v.shape}")
            if is_traced(v) or name == "adiabatic":
                continue
            a = np.asarray(v, dtype=float)
            lo, hi, lo_open, hi_open = r
            bad = ~np.isfinite(a)
            if lo is not None:
                bad |= (a <= lo) if lo_open else (a < lo)
            if hi is not None:
                bad |= (a >= hi) if hi_open else (a > hi)
            if np.any(bad):
                raise ValueError(f"Plant.{name} must be finite and in {_fmt(r)} [{unit}], got "
                                 f"{a.tolist()}")
        _check_dispersion(self.dispersion)

    def batch_size(self) -> int | None:
        """The leading size of per-scenario fields, or None for one plant."""
        sizes = {getattr(self, n).shape[0] for n in ARRAY_FIELDS
                 if getattr(self, n).ndim > len(FIELD_RANGES[n][0])}
        if len(sizes) > 1:
            raise ValueError(f"Plant: per-scenario fields have different leading sizes "
                             f"{sorted(sizes)}")
        return sizes.pop() if sizes else None

    def sample_engines(self, key, n: int, base: EngineParams | None = None, *,
                       distribution: str = "normal") -> EngineParams:
        """`n` engines of this plant's dispersion around `base` (`sample_fleet`; fields
        with a leading (n,) axis). Without a dispersion: `base` broadcast to n."""
        from ._fleet import sample_fleet

        return sample_fleet(key, n, dict(self.dispersion), base, distribution=distribution)

    def sample_engine(self, key, base: EngineParams | None = None) -> EngineParams:
        """One engine of this plant's dispersion (shared fields, for one scenario)."""
        fleet = self.sample_engines(key, 1, base)
        return jax.tree.map(lambda x: x[0], fleet)

    def describe(self) -> dict:
        """The plant as JSON-ready values (for a dataset's side-car)."""
        out = {n: np.asarray(getattr(self, n)).tolist() for n in ARRAY_FIELDS}
        out["dispersion"] = {k: v for k, v in self.dispersion}
        return out


def _check_dispersion(dispersion) -> None:
    if not isinstance(dispersion, tuple):
        raise ValueError(f"Plant.dispersion must be a tuple of (name, relative std) pairs, "
                         f"got {type(dispersion).__name__}")
    for item in dispersion:
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)):
            raise ValueError(f"Plant.dispersion: each entry must be (name, relative std), got "
                             f"{item!r}")
        name, rel = item
        if name not in PARAM_NAMES:
            raise ValueError(f"Plant.dispersion: unknown parameter {name!r} (allowed: "
                             f"{', '.join(PARAM_NAMES)})")
        if isinstance(rel, bool) or not isinstance(rel, int | float) or not (
                np.isfinite(rel) and 0.0 <= rel <= 0.5):
            raise ValueError(f"Plant.dispersion[{name!r}] must be a relative std in [0, 0.5], "
                             f"got {rel!r}")


FLEET_DISPERSED = ("V_i", "m_at1", "s_i", "I_ac", "friction", "tau_f")
"""The parameters the `"dispersion"` preset disperses (volume, throttle, breathing,
inertia, friction, film)."""

PLANT_PRESETS: dict[str, dict] = {
    "nominal": {},
    "fuel_film_map": {"film_weight": 1.0},
    "slow_ego": {"ego_lag_s": 0.15, "ego_delay_s": 0.1},
    "coloured_noise": {"noise_ar": (0.5, 0.8, 0.9, 0.8)},
    "drift": {"drift_rate": (0.0, 1e-5, 1e-5, 1e-5), "drift_rw": (5e-5, 1e-4, 5e-5, 1e-4)},
    "adiabatic": {"adiabatic": True},
    "dispersion": {"dispersion": tuple((n, 0.03) for n in sorted(FLEET_DISPERSED))},
}
"""The named plant variants, as `Plant` fields (`make_plant`). `"mismatched"` combines
`dispersion`, `fuel_film_map`, `slow_ego` and `coloured_noise`."""
PLANT_PRESETS["mismatched"] = {k: v for name in ("dispersion", "fuel_film_map", "slow_ego",
                                                 "coloured_noise")
                               for k, v in PLANT_PRESETS[name].items()}
PLANT_NAMES: tuple[str, ...] = tuple(PLANT_PRESETS)


def parse_plant_names(spec) -> tuple[str, ...]:
    """`"a,b"` or `("a", "b")` -> the preset names, checked (a `ValueError` naming an
    unknown one, with the closest name and the allowed ones)."""
    if spec is None:
        return ("nominal",)
    names = spec.split(",") if isinstance(spec, str) else list(spec)
    out = []
    for name in names:
        if not isinstance(name, str):
            raise ValueError(f"plant: preset names must be strings, got {name!r}")
        name = name.strip()
        if name not in PLANT_PRESETS:
            hit = difflib.get_close_matches(name, PLANT_NAMES, n=1, cutoff=0.6)
            hint = f"; did you mean {hit[0]!r}?" if hit else ""
            raise ValueError(f"plant: unknown preset {name!r}{hint} (allowed: "
                             f"{', '.join(PLANT_NAMES)})")
        out.append(name)
    if not out:
        raise ValueError(f"plant: no preset named (allowed: {', '.join(PLANT_NAMES)})")
    return tuple(out)


def make_plant(spec: str | Sequence[str] | None = "nominal", **fields) -> Plant:
    """A `Plant` from named presets (`PLANT_PRESETS`: a comma-separated string or a
    sequence, combined in order, a later one winning on a shared field) and `Plant`
    fields given by name (`make_plant("slow_ego", ego_delay_s=0.2)`)."""
    values: dict = {}
    for name in parse_plant_names(spec):
        values.update(PLANT_PRESETS[name])
    allowed = {f.name for f in dataclasses.fields(Plant)}
    unknown = sorted(set(fields) - allowed)
    if unknown:
        raise ValueError(f"make_plant: unknown field(s) {unknown} (allowed: "
                         f"{', '.join(sorted(allowed))})")
    values.update(fields)
    if isinstance(values.get("dispersion"), Mapping):
        values["dispersion"] = tuple(sorted(values["dispersion"].items()))
    return Plant(**values)


def stack_plants(plants: Sequence[Plant]) -> Plant:
    """One `Plant` with a leading (B,) axis from B single plants (a batch of mixed
    variants for `simulate_closed_loop_batch` or `vmap`). The dispersion is dropped (the
    engines are the simulators' `params`: draw them first with `sample_engines`)."""
    plants = list(plants)
    if not plants or not all(isinstance(p, Plant) for p in plants):
        raise ValueError("stack_plants: give a non-empty sequence of Plant")
    if any(p.batch_size() is not None for p in plants):
        raise ValueError("stack_plants: each plant must be one scenario (no leading axis)")
    plants = [dataclasses.replace(p, dispersion=()) for p in plants]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *plants)


# ------------------------------------------------------------ for the simulators


@dataclasses.dataclass(frozen=True)
class PlantFlags:
    """Which departures a plant switches on (static, from concrete values; all on for a
    traced plant). `adiabatic`: "off", "all" (static form) or "mixed" (per scenario)."""

    film: bool
    adiabatic: str
    ego: bool
    coloured: bool
    drift: bool
    walk: bool
    taps: int

    @property
    def sensors(self) -> bool:
        return self.ego or self.coloured or self.drift


def plant_flags(plant: Plant, dt: float) -> PlantFlags:
    """The static flags of `plant` at the sample period `dt` [s]."""
    if is_traced(plant):
        return PlantFlags(True, "mixed", True, True, True, True,
                          int(np.floor(MAX_EGO_DELAY_S / dt + 1e-6)) + 3)
    any_ = lambda name: bool(np.any(np.asarray(getattr(plant, name)) != 0))
    adi = np.asarray(plant.adiabatic)
    adiabatic = "all" if np.all(adi) else ("mixed" if np.any(adi) else "off")
    delay = float(np.max(np.asarray(plant.ego_delay_s)))
    return PlantFlags(film=any_("film_weight"), adiabatic=adiabatic,
                      ego=any_("ego_lag_s") or any_("ego_delay_s"),
                      coloured=any_("noise_ar"),
                      drift=any_("drift_rate") or any_("drift_rw"), walk=any_("drift_rw"),
                      taps=int(np.floor(delay / dt + 1e-6)) + 3)


def plant_options(plant: Plant, flags: PlantFlags, options: ModelOptions) -> ModelOptions:
    """`options` with the plant's physics (`ModelOptions.physics`); `options` itself when
    the plant changes nothing in the vector field."""
    if not isinstance(options, ModelOptions):
        raise TypeError(f"options must be a ModelOptions, got {type(options).__name__}")
    form = "adiabatic" if flags.adiabatic == "all" else options.pressure_form
    if not flags.film and flags.adiabatic != "mixed":
        if form == options.pressure_form:
            return options
        return dataclasses.replace(options, pressure_form=form)
    physics = PlantPhysics(
        film_weight=plant.film_weight if flags.film else None,
        film_x=plant.film_x if flags.film else None,
        film_tau=plant.film_tau if flags.film else None,
        adiabatic=plant.adiabatic if flags.adiabatic == "mixed" else None)
    return dataclasses.replace(options, pressure_form=form, physics=physics)


def plant_chain(plant: Plant, flags: PlantFlags, sensors, dt: float, *, column=False):
    """The plant's `SensorChain` (None when it has no sensor departures). `column`: the
    batched kernel's layout, shared (4,) fields as (4, 1) against (4, b) readings."""
    if not flags.sensors:
        return None
    col = (lambda x: x[:, None] if x.ndim == 1 else x) if column else (lambda x: x)
    if sensors is not None and column:
        sensors = jax.tree.map(col, sensors)
    return SensorChain(sensors, plant.ego_lag_s, plant.ego_delay_s, col(plant.noise_ar),
                       col(plant.drift_rate), col(plant.drift_rw), dt=dt, taps=flags.taps,
                       ego=flags.ego, coloured=flags.coloured, drift=flags.drift,
                       walk=flags.walk)


def check_plant(plant, batch: int | None = None, *, keyed: bool = True):
    """A simulator's `plant` argument checked: a `Plant` or None; per-scenario fields
    only in a batch (of that size); a random-walk drift needs noise keys. Returns
    `(plant or None, per_scenario)`; the nominal plant comes back as None."""
    if plant is None:
        return None, False
    if not isinstance(plant, Plant):
        raise TypeError(f"plant must be a Plant (mvem_jax.make_plant) or None, got "
                        f"{type(plant).__name__}")
    size = plant.batch_size()
    if size is not None and batch is None:
        raise ValueError("plant: a Plant with a leading batch axis is for "
                         "simulate_closed_loop_batch (or vmap); give one plant here")
    if size is not None and size != batch:
        raise ValueError(f"plant: per-scenario fields have leading size {size}, the batch "
                         f"has {batch} scenarios")
    if not is_traced(plant):
        if not keyed and np.any(np.asarray(plant.drift_rw) != 0):
            raise ValueError("plant.drift_rw > 0 (a random-walk drift) needs noise keys: "
                             "pass key= (and noise=)")
        flags = plant_flags(plant, 1.0)
        if not (flags.film or flags.adiabatic != "off" or flags.sensors):
            return None, False
    if size is not None:  # every field per scenario
        plant = dataclasses.replace(plant, **{
            n: jnp.broadcast_to(getattr(plant, n), (batch, *FIELD_RANGES[n][0]))
            for n in ARRAY_FIELDS})
    return plant, size is not None


def cast_plant(plant: Plant, dtype) -> Plant:
    """The plant's float fields in `dtype` (the simulation's)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating)
                        else x, plant)


def apply_plant(plant: Plant | None, options: ModelOptions, sensors, dt: float, dtype):
    """One scenario's `(options, sensors)` with the plant in: the physics in `options`,
    the sensor departures as a `SensorChain` in place of `sensors` (`SensorOptions` or
    None, which the chain then contains)."""
    if plant is None:
        return options, sensors
    flags = plant_flags(plant, dt)
    plant = cast_plant(plant, dtype)
    chain = plant_chain(plant, flags, sensors, dt)
    return plant_options(plant, flags, options), sensors if chain is None else chain
