"""Faults as data (docs/architecture.md): six kinds, each a signed magnitude with a window.

A `FaultSet` holds one magnitude, onset and end per fault kind; "no fault" is
magnitude 0, and several faults may be active at once. A fault acts on the samples k
with onset ≤ t_k < end (the window is resolved at the sample instants, like the
inputs, so nothing in the vector field looks anything up by time). A fault may ramp:
with `ramp_s` > 0 its magnitude grows linearly from 0 at the onset to full at
onset + ramp_s (default 0: a step, bit for bit the same as without the field).

Other fault shapes are data too: an intermittent fault (`period_s`, `duty`: in force for
the first `duty` share of every period from the onset), an additive sensor offset
(`offset`, in the output's units, ramped like the magnitude), and a stuck sensor (`stuck`:
the reading is the constant `offset` while the fault is in force). These four fields go
together: `None` (a fault set without them, the default of `make_faults` when no fault
uses them) adds no leaf and no operation, so the multiplicative faults run exactly the
program, and give exactly the numbers, they give without the fields; `filled()` gives the
same faults with the fields at their neutral values (0, 1, 0, 0), whose readings agree to
rounding (XLA compiles the longer program with its own rounding, ~1 ulp).
"""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import is_traced

FAULT_NAMES: tuple[str, ...] = (
    "speed_sensor",
    "pressure_sensor",
    "temperature_sensor",
    "afr_sensor",
    "air_leak",
    "injector",
)
"""Fault kinds in the order used everywhere (index i ↔ classifier class i + 1)."""

PAPER_MAGNITUDES: dict[str, float] = {
    "speed_sensor": 0.10,
    "pressure_sensor": 0.15,
    "temperature_sensor": 0.10,
    "afr_sensor": 0.20,
    "air_leak": 0.10,
    "injector": -0.15,
}
"""The paper's Table 3 as signed fractions (sensor ×(1+f), leak f·ṁ_at, injector ×(1+f))."""

N_FAULTS = len(FAULT_NAMES)
SENSOR_SLICE = slice(0, 4)
LEAK, INJECTOR = 4, 5
# a fault magnitude f is a signed fraction in this closed range (|f| < 1 keeps every gain
# 1 + f and every leak share positive)
MAGNITUDE_RANGE = (-0.99, 0.99)
_MAG_RANGE = MAGNITUDE_RANGE


def fault_index(name: str) -> int:
    """Index of a fault kind; a clear error for an unknown name."""
    try:
        return FAULT_NAMES.index(name)
    except ValueError:
        raise ValueError(
            f"unknown fault name {name!r}; allowed names: {', '.join(FAULT_NAMES)}"
        ) from None


class FaultSet(eqx.Module):
    """Magnitudes and windows of the six fault kinds (order `FAULT_NAMES`).

    **Fields:**
    - `magnitude` [-] (6,): signed fractions; 0 = healthy. Sensor faults scale the
      measurement by (1 + f), the air leak removes f·ṁ_at from the manifold, the
      injector delivers (1 + f)·command.
    - `onset_s` [s] (6,): start of each fault window (inclusive).
    - `end_s` [s] (6,): end of each window (exclusive); `inf` for a permanent fault.
    - `ramp_s` [s] (6,): rise time of each fault, finite and ≥ 0: the magnitude in force
      grows linearly from 0 at `onset_s` to `magnitude` at `onset_s + ramp_s` (then
      stays); 0 (the default) is a step.
    - `period_s` [s] (6,): ≥ 0; > 0 makes the fault intermittent: inside its window it is
      in force for t − onset_s mod period_s < duty · period_s, else absent; 0 (the
      default) is a continuous fault.
    - `duty` [-] (6,): in (0, 1], the share of each period in force (default 1).
    - `offset` (6,): additive sensor offsets in the units of the outputs (speed [rpm],
      pressure [bar], temperature [K], AFR [-]), added to the reading while the fault is
      in force (ramped like the magnitude); 0 (the default) for none, and always 0 for
      the air leak and the injector.
    - `stuck` [-] (6,): 1 makes the sensor read the constant `offset` alone while the
      fault is in force (a stuck sensor), 0 (the default) reads the engine; 0 for the air
      leak and the injector.

    `period_s`, `duty`, `offset` and `stuck` are all `None` or all arrays (one given, the
    others take their neutral values; module docstring).
    """

    magnitude: Float[Array, "6"]
    onset_s: Float[Array, "6"]
    end_s: Float[Array, "6"]
    ramp_s: Float[Array, "6"]
    period_s: Float[Array, "6"] | None
    duty: Float[Array, "6"] | None
    offset: Float[Array, "6"] | None
    stuck: Float[Array, "6"] | None

    def __init__(self, magnitude, onset_s, end_s, ramp_s=None, period_s=None, duty=None,
                 offset=None, stuck=None):
        self.magnitude = jnp.asarray(magnitude)
        self.onset_s = jnp.asarray(onset_s)
        self.end_s = jnp.asarray(end_s)
        # defaults have the magnitudes' shape and dtype, so that a batch of FaultSets
        # (fields (B, 6)) vmaps over every field alike
        self.ramp_s = (jnp.zeros(jnp.shape(self.magnitude)) if ramp_s is None
                       else jnp.asarray(ramp_s))
        dt = self.magnitude.dtype
        dt = dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)
        like = lambda v, x: (jnp.full(jnp.shape(self.magnitude), v, dt) if x is None
                             else jnp.asarray(x))
        shaped = any(x is not None for x in (period_s, duty, offset, stuck))
        self.period_s = like(0.0, period_s) if shaped else None
        self.duty = like(1.0, duty) if shaped else None
        self.offset = like(0.0, offset) if shaped else None
        self.stuck = like(0.0, stuck) if shaped else None

    def __check_init__(self):
        for name in _FIELDS:
            if getattr(self, name) is None:
                continue
            shape = jnp.shape(getattr(self, name))
            if shape[-1:] != (N_FAULTS,):
                raise ValueError(f"FaultSet.{name} must have last axis {N_FAULTS}, got {shape}")
        # Concrete values are checked now; traced ones by `check_faults` inside jit.
        if not is_traced([getattr(self, n) for n in _FIELDS]):
            _check_shapes_concrete(self)

    @property
    def shaped(self) -> bool:
        """Whether the fault set carries the intermittent/offset/stuck fields."""
        return self.offset is not None

    def filled(self) -> FaultSet:
        """The same faults with `period_s`, `duty`, `offset`, `stuck` as arrays (their
        neutral values where absent): fault sets of both kinds then stack into a batch."""
        if self.shaped:
            return self
        return FaultSet(self.magnitude, self.onset_s, self.end_s, self.ramp_s,
                        offset=jnp.zeros(jnp.shape(self.magnitude), self.magnitude.dtype))

    def _on(self, t):
        """The window (onset ≤ t < end) and, for an intermittent fault, its on-phase."""
        on = (t >= self.onset_s) & (t < self.end_s)
        if not self.shaped:
            return on
        period = jnp.asarray(self.period_s)
        pulsing = period > 0
        safe = jnp.where(pulsing, period, 1.0)
        phase = jnp.mod(t - self.onset_s, safe) < self.duty * safe
        return on & jnp.where(pulsing, phase, True)

    def _ramp(self, t):
        ramp = jnp.asarray(self.ramp_s)
        rising = ramp > 0
        frac = jnp.clip((t - self.onset_s) / jnp.where(rising, ramp, 1.0), 0.0, 1.0)
        return jnp.where(rising, frac, 1.0).astype(jnp.result_type(self.magnitude))

    def active(self, t) -> Float[Array, "6"]:
        """Magnitudes in force at time `t` [s]: f_i · min((t − onset_i) / ramp_i, 1) where
        onset_i ≤ t < end_i (f_i itself where ramp_i = 0) and, for an intermittent fault,
        in an on-phase; else 0."""
        return jnp.where(self._on(t), self.magnitude * self._ramp(t), 0.0)

    def sensor_offsets(self, t):
        """The sensors' additive offsets and stuck flags in force at time `t` [s]:
        `(offset (4,) [output units], stuck (4,) bool)` (`measure`); `(None, None)` for
        a fault set without them."""
        if not self.shaped:
            return None, None
        on = self._on(t)[..., SENSOR_SLICE]
        off = jnp.where(on, self.offset[..., SENSOR_SLICE] * self._ramp(t)[..., SENSOR_SLICE],
                        0.0)
        return off, on & (self.stuck[..., SENSOR_SLICE] > 0)

    def in_force(self, t):
        """(6,) bool: which faults act at time `t` [s] (a magnitude, an offset or a stuck
        sensor in force); the per-sample label is the first of them."""
        if not self.shaped:
            return self.active(t) != 0
        on = self._on(t)
        extra = on & ((self.offset * self._ramp(t) != 0) | (self.stuck > 0))
        return (self.active(t) != 0) | extra


_FIELDS = ("magnitude", "onset_s", "end_s", "ramp_s", "period_s", "duty", "offset", "stuck")
_SHAPE_KEYS = ("ramp_s", "period_s", "duty", "offset", "stuck")
_DEFAULTS = {"ramp_s": 0.0, "period_s": 0.0, "duty": 1.0, "offset": 0.0, "stuck": 0.0}
_SPEC_KEYS = ("magnitude", "onset_s", "end_s", *_SHAPE_KEYS)


def _check_shapes_concrete(f: FaultSet):
    mag = np.asarray(f.magnitude)
    if not np.all(np.isfinite(mag)) or np.any(mag < _MAG_RANGE[0]) or np.any(
        mag > _MAG_RANGE[1]
    ):
        raise ValueError(
            f"fault magnitude must be finite and in [{_MAG_RANGE[0]}, {_MAG_RANGE[1]}]"
            f" (a signed fraction), got {mag.tolist()}"
        )
    on, end = np.asarray(f.onset_s), np.asarray(f.end_s)
    if np.any(end < on):
        bad = np.any((end < on).reshape(-1, N_FAULTS), axis=0)
        names = [FAULT_NAMES[i] for i in np.flatnonzero(bad)]
        raise ValueError(f"fault end_s precedes onset_s for {names}:"
                         f" onset_s={on.tolist()}, end_s={end.tolist()}")
    ramp = np.asarray(f.ramp_s)
    if not np.all(np.isfinite(ramp) & (ramp >= 0)):
        raise ValueError(f"fault ramp_s must be finite and >= 0 [s], got {ramp.tolist()}")
    if not f.shaped:
        return
    period, duty = np.asarray(f.period_s), np.asarray(f.duty)
    if not np.all(np.isfinite(period) & (period >= 0)):
        raise ValueError(f"fault period_s must be finite and >= 0 [s], got {period.tolist()}")
    if not np.all((duty > 0) & (duty <= 1)):
        raise ValueError(f"fault duty must be in (0, 1], got {duty.tolist()}")
    offset, stuck = np.asarray(f.offset), np.asarray(f.stuck)
    if not np.all(np.isfinite(offset)):
        raise ValueError(f"fault offset must be finite, got {offset.tolist()}")
    if not np.all((stuck == 0) | (stuck == 1)):
        raise ValueError(f"fault stuck must be 0 or 1, got {stuck.tolist()}")
    actuator = (offset != 0) | (stuck != 0)
    if np.any(actuator.reshape(-1, N_FAULTS)[:, SENSOR_SLICE.stop:]):
        raise ValueError("fault offset and stuck apply to the four sensors only (speed_sensor"
                         " .. afr_sensor); they must be 0 for air_leak and injector, got "
                         f"offset={offset.tolist()}, stuck={stuck.tolist()}")


def no_faults(dtype=None) -> FaultSet:
    """The healthy engine: all magnitudes 0."""
    z = jnp.zeros(N_FAULTS, dtype=dtype)
    return FaultSet(z, z, jnp.full(N_FAULTS, jnp.inf, dtype=dtype), z)


def make_faults(spec: Mapping[str, tuple[float, ...] | float | Mapping] | None = None,
                dtype=None) -> FaultSet:
    """Build a `FaultSet` from `{name: magnitude}` (permanent),
    `{name: (magnitude, onset_s, end_s)}`, `{name: (magnitude, onset_s, end_s, ramp_s)}`
    (a ramp: the magnitude grows linearly over `ramp_s` seconds from the onset) or
    `{name: {field: value}}` with any of the fields `magnitude` (default 0), `onset_s`
    (0), `end_s` (inf), `ramp_s` (0), `period_s` (0), `duty` (1), `offset` (0) and
    `stuck` (0 or 1) of `FaultSet`; kinds not named are healthy.

    Errors name the fault: unknown names or fields, an end before the onset, a magnitude
    out of range, a ramp time or period not finite or negative, a duty outside (0, 1], an
    offset or a stuck flag on the air leak or the injector."""
    if spec is not None and not isinstance(spec, Mapping):
        raise TypeError("spec must be a mapping {name: magnitude} or {name: (magnitude, "
                        f"onset_s, end_s)}}, e.g. {{'air_leak': 0.1}}; got "
                        f"{type(spec).__name__} {spec!r}")
    cols = {"magnitude": np.zeros(N_FAULTS), "onset_s": np.zeros(N_FAULTS),
            "end_s": np.full(N_FAULTS, np.inf),
            **{k: np.full(N_FAULTS, v) for k, v in _DEFAULTS.items()}}
    for name, value in (spec or {}).items():
        if not isinstance(name, str):
            raise TypeError(f"fault names must be strings, got {name!r}")
        i = fault_index(name)
        if isinstance(value, Mapping):
            unknown = sorted(set(value) - set(_SPEC_KEYS))
            if unknown:
                raise ValueError(f"fault {name!r}: unknown fields {unknown}; allowed: "
                                 f"{', '.join(_SPEC_KEYS)}")
            value = {k: value.get(k, cols[k][i] if k != "magnitude" else 0.0)
                     for k in _SPEC_KEYS}
        else:
            if np.ndim(value) == 0:
                value = (value, 0.0, np.inf)
            if np.ndim(value) != 1 or len(value) not in (3, 4):
                raise ValueError(f"fault {name!r}: expected magnitude, (magnitude, onset_s, "
                                 "end_s), (magnitude, onset_s, end_s, ramp_s) or a mapping "
                                 f"of the fields {', '.join(_SPEC_KEYS)}")
            value = dict(zip(_SPEC_KEYS, (*value, 0.0)[:4]), **{k: _DEFAULTS[k]
                                                               for k in _SHAPE_KEYS[1:]})
        try:
            v = {k: float(x) for k, x in value.items()}
        except (TypeError, ValueError):
            raise ValueError(f"fault {name!r}: magnitude, onset_s, end_s (and the other "
                             f"fields) must be numbers, got {value!r}") from None
        m, o, e, r = v["magnitude"], v["onset_s"], v["end_s"], v["ramp_s"]
        if not np.isfinite(m) or not _MAG_RANGE[0] <= m <= _MAG_RANGE[1]:
            raise ValueError(f"fault {name!r}: magnitude must be in "
                             f"[{_MAG_RANGE[0]}, {_MAG_RANGE[1]}], got {m}")
        if not np.isfinite(o) or np.isnan(e):
            raise ValueError(f"fault {name!r}: onset_s must be finite, got {o}")
        if e < o:
            raise ValueError(f"fault {name!r}: end_s={e} precedes onset_s={o}")
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"fault {name!r}: ramp_s must be finite and >= 0 [s], got {r}")
        if not np.isfinite(v["period_s"]) or v["period_s"] < 0:
            raise ValueError(f"fault {name!r}: period_s must be finite and >= 0 [s], got "
                             f"{v['period_s']}")
        if not 0 < v["duty"] <= 1:
            raise ValueError(f"fault {name!r}: duty must be in (0, 1], got {v['duty']}")
        if not np.isfinite(v["offset"]):
            raise ValueError(f"fault {name!r}: offset must be finite, got {v['offset']}")
        if v["stuck"] not in (0.0, 1.0):
            raise ValueError(f"fault {name!r}: stuck must be 0 or 1, got {v['stuck']}")
        if i >= SENSOR_SLICE.stop and (v["offset"] != 0 or v["stuck"] != 0):
            raise ValueError(f"fault {name!r}: offset and stuck apply to the sensors only")
        for k in _SPEC_KEYS:
            cols[k][i] = v[k]
    shaped = any(np.any(cols[k] != _DEFAULTS[k]) for k in _SHAPE_KEYS[1:])
    keys = _SPEC_KEYS if shaped else _SPEC_KEYS[:4]
    return FaultSet(*(jnp.asarray(cols[k], dtype) for k in keys))


def check_faults(faults: FaultSet) -> FaultSet:
    """Traced-value checks (inside `jit`): magnitudes in range, end ≥ onset, ramp and
    period ≥ 0, duty in (0, 1]. Returns the fault set, which must be used (so the check
    is kept)."""
    bad_mag = jnp.any((faults.magnitude < _MAG_RANGE[0]) | (faults.magnitude > _MAG_RANGE[1])
                      | ~jnp.isfinite(faults.magnitude))
    mag = eqx.error_if(faults.magnitude, bad_mag,
                       f"fault magnitude must be in [{_MAG_RANGE[0]}, {_MAG_RANGE[1]}]")
    end = eqx.error_if(faults.end_s, jnp.any(faults.end_s < faults.onset_s),
                       "fault end_s precedes onset_s")
    ramp = eqx.error_if(faults.ramp_s, jnp.any(~jnp.isfinite(faults.ramp_s)
                                               | (faults.ramp_s < 0)),
                        "fault ramp_s must be finite and >= 0")
    if not faults.shaped:
        return FaultSet(mag, faults.onset_s, end, ramp)
    period = eqx.error_if(faults.period_s, jnp.any(~jnp.isfinite(faults.period_s)
                                                   | (faults.period_s < 0)),
                          "fault period_s must be finite and >= 0")
    duty = eqx.error_if(faults.duty, jnp.any(~(faults.duty > 0) | (faults.duty > 1)),
                        "fault duty must be in (0, 1]")
    return FaultSet(mag, faults.onset_s, end, ramp, period, duty, faults.offset, faults.stuck)


def sensor_factors(active: Float[Array, "6"]) -> Float[Array, "4"]:
    """Multiplicative factors (1 + f) on the measured speed, pressure, temperature, AFR."""
    return 1.0 + active[SENSOR_SLICE]
