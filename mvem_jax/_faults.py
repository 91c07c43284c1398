"""Faults as data (docs/architecture.md): six kinds, each a signed magnitude with a window.

A `FaultSet` holds one magnitude, onset and end per fault kind; "no fault" is
magnitude 0, and several faults may be active at once. A fault acts on the samples k
with onset ≤ t_k < end (the window is resolved at the sample instants, like the
inputs, so nothing in the vector field looks anything up by time). A fault may ramp:
with `ramp_s` > 0 its magnitude grows linearly from 0 at the onset to full at
onset + ramp_s (default 0: a step, bit for bit the same as without the field).
"""

from __future__ import annotations

from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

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
    """

    magnitude: Float[Array, "6"]
    onset_s: Float[Array, "6"]
    end_s: Float[Array, "6"]
    ramp_s: Float[Array, "6"]

    def __init__(self, magnitude, onset_s, end_s, ramp_s=None):
        self.magnitude = jnp.asarray(magnitude)
        self.onset_s = jnp.asarray(onset_s)
        self.end_s = jnp.asarray(end_s)
        # the default step has the magnitudes' shape, so that a batch of FaultSets
        # (fields (B, 6)) vmaps over every field alike
        self.ramp_s = (jnp.zeros(jnp.shape(self.magnitude)) if ramp_s is None
                       else jnp.asarray(ramp_s))

    def __check_init__(self):
        for name in ("magnitude", "onset_s", "end_s", "ramp_s"):
            shape = jnp.shape(getattr(self, name))
            if shape[-1:] != (N_FAULTS,):
                raise ValueError(f"FaultSet.{name} must have last axis {N_FAULTS}, got {shape}")
        # Concrete values are checked now; traced ones by `check_faults` inside jit.
        if not any(isinstance(getattr(self, n), jax.core.Tracer)
                   for n in ("magnitude", "onset_s", "end_s", "ramp_s")):
            mag = np.asarray(self.magnitude)
            if not np.all(np.isfinite(mag)) or np.any(mag < _MAG_RANGE[0]) or np.any(
                mag > _MAG_RANGE[1]
            ):
                raise ValueError(
                    f"fault magnitude must be finite and in [{_MAG_RANGE[0]}, {_MAG_RANGE[1]}]"
                    f" (a signed fraction), got {mag.tolist()}"
                )
            on, end = np.asarray(self.onset_s), np.asarray(self.end_s)
            if np.any(end < on):
                bad = np.any((end < on).reshape(-1, N_FAULTS), axis=0)
                names = [FAULT_NAMES[i] for i in np.flatnonzero(bad)]
                raise ValueError(f"fault end_s precedes onset_s for {names}:"
                                 f" onset_s={on.tolist()}, end_s={end.tolist()}")
            ramp = np.asarray(self.ramp_s)
            if not np.all(np.isfinite(ramp) & (ramp >= 0)):
                raise ValueError(f"fault ramp_s must be finite and >= 0 [s], got "
                                 f"{ramp.tolist()}")

    def active(self, t) -> Float[Array, "6"]:
        """Magnitudes in force at time `t` [s]: f_i · min((t − onset_i) / ramp_i, 1) where
        onset_i ≤ t < end_i (f_i itself where ramp_i = 0), else 0."""
        on = (t >= self.onset_s) & (t < self.end_s)
        ramp = jnp.asarray(self.ramp_s)
        rising = ramp > 0
        frac = jnp.clip((t - self.onset_s) / jnp.where(rising, ramp, 1.0), 0.0, 1.0)
        frac = jnp.where(rising, frac, 1.0).astype(jnp.result_type(self.magnitude))
        return jnp.where(on, self.magnitude * frac, 0.0)


def no_faults(dtype=None) -> FaultSet:
    """The healthy engine: all magnitudes 0."""
    z = jnp.zeros(N_FAULTS, dtype=dtype)
    return FaultSet(z, z, jnp.full(N_FAULTS, jnp.inf, dtype=dtype), z)


def make_faults(spec: Mapping[str, tuple[float, ...] | float] | None = None,
                dtype=None) -> FaultSet:
    """Build a `FaultSet` from `{name: magnitude}` (permanent),
    `{name: (magnitude, onset_s, end_s)}` or `{name: (magnitude, onset_s, end_s, ramp_s)}`
    (a ramp: the magnitude grows linearly over `ramp_s` seconds from the onset); kinds not
    named are healthy.

    Errors name the fault: unknown names, an end before the onset, a magnitude out of
    range, a ramp time not finite or negative."""
    if spec is not None and not isinstance(spec, Mapping):
        raise TypeError("spec must be a mapping {name: magnitude} or {name: (magnitude, "
                        f"onset_s, end_s)}}, e.g. {{'air_leak': 0.1}}; got "
                        f"{type(spec).__name__} {spec!r}")
    mag = np.zeros(N_FAULTS)
    on = np.zeros(N_FAULTS)
    end = np.full(N_FAULTS, np.inf)
    ramp = np.zeros(N_FAULTS)
    for name, value in (spec or {}).items():
        if not isinstance(name, str):
            raise TypeError(f"fault names must be strings, got {name!r}")
        i = fault_index(name)
        if np.ndim(value) == 0:
            value = (value, 0.0, np.inf)
        if np.ndim(value) != 1 or len(value) not in (3, 4):
            raise ValueError(f"fault {name!r}: expected magnitude, (magnitude, onset_s, end_s) "
                             "or (magnitude, onset_s, end_s, ramp_s)")
        try:
            m, o, e, r = (float(v) for v in (*value, 0.0)[:4])
        except (TypeError, ValueError):
            raise ValueError(f"fault {name!r}: magnitude, onset_s, end_s (and ramp_s) must be "
                             f"numbers, got {value!r}") from None
        if not np.isfinite(m) or not _MAG_RANGE[0] <= m <= _MAG_RANGE[1]:
            raise ValueError(f"fault {name!r}: magnitude must be in "
                             f"[{_MAG_RANGE[0]}, {_MAG_RANGE[1]}], got {m}")
        if not np.isfinite(o) or np.isnan(e):
            raise ValueError(f"fault {name!r}: onset_s must be finite, got {o}")
        if e < o:
            raise ValueError(f"fault {name!r}: end_s={e} precedes onset_s={o}")
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"fault {name!r}: ramp_s must be finite and >= 0 [s], got {r}")
        mag[i], on[i], end[i], ramp[i] = m, o, e, r
    return FaultSet(jnp.asarray(mag, dtype), jnp.asarray(on, dtype), jnp.asarray(end, dtype),
                    jnp.asarray(ramp, dtype))


def check_faults(faults: FaultSet) -> FaultSet:
    """Traced-value checks (inside `jit`): magnitudes in range, end ≥ onset, ramp ≥ 0.
    Returns the fault set, which must be used (so the check is kept)."""
    bad_mag = jnp.any((faults.magnitude < _MAG_RANGE[0]) | (faults.magnitude > _MAG_RANGE[1])
                      | ~jnp.isfinite(faults.magnitude))
    mag = eqx.error_if(faults.magnitude, bad_mag,
                       f"fault magnitude must be in [{_MAG_RANGE[0]}, {_MAG_RANGE[1]}]")
    end = eqx.error_if(faults.end_s, jnp.any(faults.end_s < faults.onset_s),
                       "fault end_s precedes onset_s")
    ramp = eqx.error_if(faults.ramp_s, jnp.any(~jnp.isfinite(faults.ramp_s)
                                               | (faults.ramp_s < 0)),
                        "fault ramp_s must be finite and >= 0")
    return FaultSet(mag, faults.onset_s, end, ramp)


def sensor_factors(active: Float[Array, "6"]) -> Float[Array, "4"]:
    """Multiplicative factors (1 + f) on the measured speed, pressure, temperature, AFR."""
    return 1.0 + active[SENSOR_SLICE]
