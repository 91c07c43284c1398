"""The plant of a sweep's scenarios: a fleet of engines and the plant's model options.

An `EngineSpec` makes the *plant* of every scenario a member of a fleet: its
`EngineParams` are the nominal ones with the named parameters dispersed
(`mvem_jax.sample_fleet`, a relative std per parameter), and it may run other model
options than the detector's model (`pressure_form`, `delay_mode`), real sensors (lags,
quantisation) and the departures of named plant variants (`plant`: presets of
`mvem_jax.make_plant`, e.g. Hendricks' fuel-film map, a slow EGO sensor, coloured noise).
The detector and the ECU keep the nominal engine (they were trained and calibrated on
it). A preset's dispersion (`"dispersion"`, part of `"mismatched"`) is the fleet's
dispersion (`EngineSpec.dispersed`), drawn like an explicit one; a spec may not have both.

**The draw.** Scenario i (its index in the grid, `make_grid`'s order) gets the engine
`sample_fleet(fold_in(fold_in(key(seed), ENGINE_STREAM), i), 1, dispersion)`: one
engine drawn from a key of its own, so the engine of a scenario depends only on the
seed, the scenario's index and the dispersion, never on the chunk size, the number of
processes or the order in which chunks run. The draws are made once, on the host, when
the grid is built (`draw_engines`), and travel with the grid (`ScenarioGrid.engine`: only
the dispersed fields, a leading scenario axis), so chunks, padding, a resumed run and
every process of a multi-process run see the same engine.

**The kernel.** `plant_params` puts a chunk's per-scenario fields into the shared
`EngineParams` (`simulate_closed_loop_batch` takes such a mix; under the `vmap`
rollout each scenario gets its own engine). Without an `EngineSpec` the grid carries
`engine=None` and every plant is the nominal engine. The presets' other departures travel
as names (`SweepSpec.plant`, static): the kernel builds the concrete `mvem_jax.Plant`, so
the simulators run only the departures it has, and the nominal plant runs the model's
code unchanged.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import mvem_jax as mj

ENGINE_STREAM = 0x656E67  # the engines' key: fold_in(key(seed), ENGINE_STREAM), then i
DISTRIBUTIONS = ("normal", "uniform")


@dataclasses.dataclass(frozen=True)
class EngineSpec:
    """The plants of a sweep: the dispersion of the fleet and the plant's model options.

    **Fields:**
    - `dispersion`: `((name, relative std), ...)`, names from `mvem_jax.PARAM_NAMES`,
      sorted by name; std finite and >= 0 (dimensionless: 0.03 is 3 %).
    - `distribution`: `"normal"` (default) or `"uniform"` (same std).
    - `pressure_form`, `delay_mode`: the plant's `mvem_jax.ModelOptions`.
    - `sensor_lag_s` [s], `sensor_resolution` [rpm, bar, K, -]: the plant's sensor
      lags and quantisation steps (`mvem_jax.SensorOptions`), one per output in
      `mvem_jax.OUTPUT_NAMES` order (speed, pressure, temperature, AFR); 0 = off.
    - `plant`: names of `mvem_jax.PLANT_PRESETS` (a tuple, or a comma-separated string),
      combined as `mvem_jax.make_plant` combines them; default `("nominal",)`, the model.
      A preset with a dispersion (`"dispersion"`, `"mismatched"`) gives the fleet its
      dispersion: `dispersion` must then be empty (a `ValueError` otherwise). The
      `"adiabatic"` preset runs the adiabatic manifold (`options`), whatever
      `pressure_form` says.
    """

    dispersion: tuple[tuple[str, float], ...] = ()
    distribution: str = "normal"
    pressure_form: str = "isothermal"
    delay_mode: str = "lag"
    sensor_lag_s: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    sensor_resolution: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    plant: tuple[str, ...] = ("nominal",)

    def __post_init__(self):
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got "
                             f"{self.distribution!r}")
        names = self.plant.split(",") if isinstance(self.plant, str) else self.plant
        if not isinstance(names, tuple | list) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"EngineSpec.plant must be preset names (a tuple of str or "
                             f"\"a,b\"), got {self.plant!r}")
        object.__setattr__(self, "plant", tuple(n.strip() for n in names))
        try:
            disp = mj.make_plant(self.plant).dispersion
        except ValueError as e:  # "plant: unknown preset 'x'; did you mean ...?"
            raise ValueError(f"EngineSpec.{e}") from None
        if disp and self.dispersion:
            raise ValueError(f"EngineSpec: the plant {','.join(self.plant)!r} disperses the "
                             "parameters itself (preset 'dispersion'); give no dispersion "
                             "with it, or drop that preset")

    @property
    def dispersed(self) -> tuple[tuple[str, float], ...]:
        """The fleet's dispersion, `((name, relative std), ...)` sorted by name: the
        `dispersion` field, or the plant's presets' when the field is empty."""
        return self.dispersion or tuple(sorted(mj.make_plant(self.plant).dispersion))

    @property
    def names(self) -> tuple[str, ...]:
        """The dispersed parameters (`param_columns` names their columns)."""
        return tuple(n for n, _ in self.dispersed)

    @property
    def options(self) -> mj.ModelOptions:
        """The plant's model options (adiabatic with the `"adiabatic"` preset)."""
        form = "adiabatic" if "adiabatic" in self.plant else self.pressure_form
        return mj.ModelOptions(pressure_form=form, delay_mode=self.delay_mode)

    @property
    def sensors(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """`(lag_s, resolution)`, `SweepSpec.sensors` (static: `sensor_options`)."""
        return (tuple(self.sensor_lag_s), tuple(self.sensor_resolution))

    def as_dict(self) -> dict:
        """The spec as plain JSON data: `dispersion` (the drawn one, `dispersed`) as
        `{name: std}`, `pressure_form` the plant's (`options`), the sensors as
        `{output name: value}` in `mvem_jax.OUTPUT_NAMES` order, `plant` the preset names
        as a list."""
        return {"dispersion": dict(self.dispersed), "distribution": self.distribution,
                "pressure_form": self.options.pressure_form, "delay_mode": self.delay_mode,
                "sensor_lag_s": dict(zip(mj.OUTPUT_NAMES, self.sensor_lag_s)),
                "sensor_resolution": dict(zip(mj.OUTPUT_NAMES, self.sensor_resolution)),
                "plant": list(self.plant)}


NO_SENSORS = ((0.0,) * 4, (0.0,) * 4)


def sensor_options(sensors) -> mj.SensorOptions | None:
    """`SweepSpec.sensors` as the simulators' argument: `None` (ideal sensors) when every
    lag and resolution is 0."""
    lag, res = sensors
    if not any(lag) and not any(res):
        return None
    return mj.SensorOptions(lag_s=lag, resolution=res)


def engine_key(seed, index):
    """The key of scenario `index`'s engine (module docstring)."""
    base = jax.random.fold_in(jax.random.key(seed), ENGINE_STREAM)
    return jax.random.fold_in(base, index)


DRAW_BLOCK = 512  # scenarios drawn per compiled call (one compile serves any grid)


@functools.lru_cache(maxsize=16)
def _drawer(dispersion: tuple, distribution: str, base: mj.EngineParams | None):
    """The jitted draw of a block of `DRAW_BLOCK` scenarios' engines: (seed, index) ->
    the dispersed fields, each (DRAW_BLOCK, ...)."""
    base = mj.EngineParams() if base is None else base
    disp, names = dict(dispersion), [n for n, _ in dispersion]
    # the checks (names, ranges, clipping share) once, outside the trace
    mj.sample_fleet(jax.random.key(0), 1, disp, base, distribution=distribution)

    @jax.jit
    def draw(seed, index):
        def one(i):
            fleet = mj.sample_fleet(engine_key(seed, i), 1, disp, base,
                                    distribution=distribution)
            return {n: getattr(fleet, n)[0] for n in names}
        return jax.vmap(one)(index)

    return draw


def draw_engines(engine: EngineSpec, seed: int, index, base: mj.EngineParams | None = None
                 ) -> dict[str, np.ndarray] | None:
    """The dispersed fields (`EngineSpec.dispersed`) of the engines of the scenarios
    `index` (1-D ints), each a NumPy array with a leading axis `len(index)` in the dtype
    of `base`'s field; `None` when nothing is dispersed. A `ValueError` (from
    `sample_fleet`) when a dispersion would put too many draws outside a parameter's
    physical range."""
    if not engine.dispersed:
        return None
    draw = _drawer(engine.dispersed, engine.distribution, base)
    index = np.asarray(index, np.int64).reshape(-1)
    n = index.size
    padded = np.zeros(max(-(-n // DRAW_BLOCK), 1) * DRAW_BLOCK, np.uint32)
    padded[:n] = index
    parts = [jax.device_get(draw(np.uint32(seed), padded[s:s + DRAW_BLOCK]))
             for s in range(0, padded.size, DRAW_BLOCK)]
    return {name: np.concatenate([p[name] for p in parts])[:n] for name in engine.names}


def plant_params(params: mj.EngineParams, engine: dict | None) -> mj.EngineParams:
    """`params` with the fields in `engine` (per-scenario arrays, or one scenario's
    values under `vmap`) put in, cast to `params`' dtypes; `params` when `engine` is None."""
    if not engine:
        return params
    names = sorted(engine)
    return eqx.tree_at(lambda p: [getattr(p, n) for n in names], params,
                       [jnp.asarray(engine[n]).astype(jnp.result_type(getattr(params, n)))
                        for n in names])


def param_columns(engine: dict | None) -> list[tuple[str, str, int | None]]:
    """Table columns of the dispersed parameters of `engine` (`ScenarioGrid.engine`):
    `(column, name, component)`; a scalar is `param_<name>`, a coefficient vector
    `param_<name>_<i>` per component."""
    cols = []
    for name in sorted(engine or {}):
        shape = np.shape(engine[name])[1:]
        if shape == ():
            cols.append((f"param_{name}", name, None))
        else:
            cols += [(f"param_{name}_{i}", name, i) for i in range(int(np.prod(shape)))]
    return cols


def param_values(engine: dict | None, i: int) -> list[float]:
    """Scenario `i`'s values in the order of `param_columns`."""
    out = []
    for _, name, comp in param_columns(engine):
        v = np.asarray(engine[name][i])
        out.append(float(v if comp is None else v.reshape(-1)[comp]))
    return out
