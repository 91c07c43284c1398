"""The engine state, the held inputs of one sample, and the model options."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._plant_physics import PlantPhysics

PRESSURE_FORMS = ("isothermal", "adiabatic")
DELAY_MODES = ("lag", "none")
AFR_OUTPUTS = ("ego", "instant")


class EngineState(eqx.Module):
    """State of the MVEM (docs/engine.md section 2). A pytree of scalars (or, under `vmap`, arrays).

    **Fields:**
    - `p_i` [bar]: absolute manifold pressure.
    - `T_i` [K]: manifold temperature.
    - `n` [krpm]: crankshaft speed (report rpm = 1000·n).
    - `m_ff` [kg/s]: fuel-film flow into the port.
    - `lam_s` [-]: λ at the EGO sensor (first-order sensor lag).
    - `m_f_d` [kg/s]: delayed cylinder fuel flow ṁ_f(t − Δτ_d), the first-order-lag
      stand-in for the injection→torque delay (delay mode `lag`).
    - `lam_d` [-]: delayed λ(t − Δτ_e), the lag stand-in for the exhaust transport delay.

    In delay mode `none` the two lag states are carried but unused (derivative 0).
    """

    p_i: Float[Array, "*b"]
    T_i: Float[Array, "*b"]
    n: Float[Array, "*b"]
    m_ff: Float[Array, "*b"]
    lam_s: Float[Array, "*b"]
    m_f_d: Float[Array, "*b"]
    lam_d: Float[Array, "*b"]


class Inputs(eqx.Module):
    """Inputs held over one sample (zero-order hold).

    **Fields:**
    - `throttle_deg` [deg]: throttle plate angle α (valid range 15–90°).
    - `fuel_kg_s` [kg/s]: commanded injected fuel mass flow ṁ_fi (≥ 0).
    """

    throttle_deg: Float[Array, "*b"] = eqx.field(converter=jnp.asarray)
    fuel_kg_s: Float[Array, "*b"] = eqx.field(converter=jnp.asarray)


class ModelOptions(eqx.Module):
    """Structural choices of the model (static: they select equations, not values).

    **Fields:**
    - `pressure_form`: `"isothermal"` (default, the paper's eq. 1 with its sign corrected)
      or `"adiabatic"` (Hendricks 2000, mass-consistent with the temperature equation).
    - `delay_mode`: `"lag"` (default: each transport delay a first-order lag with the
      same speed-dependent time constant) or `"none"`.
    - `afr_output`: the AFR the sensors (and so the PID and the detector) report:
      `"ego"` (default, L_th·λ_s through the EGO-sensor model) or `"instant"`
      (ṁ_ap/ṁ_f).
    - `physics`: `None` (default: the model's equations) or a `PlantPhysics`, the
      departures of a plant that is not the model (a fuel-film map, a per-scenario
      pressure form), data rather than static; built by `mvem_jax.Plant`.
    """

    pressure_form: str = eqx.field(default="isothermal", static=True)
    delay_mode: str = eqx.field(default="lag", static=True)
    afr_output: str = eqx.field(default="ego", static=True)
    physics: PlantPhysics | None = None

    def __check_init__(self):
        for name, value, allowed in (
            ("pressure_form", self.pressure_form, PRESSURE_FORMS),
            ("delay_mode", self.delay_mode, DELAY_MODES),
            ("afr_output", self.afr_output, AFR_OUTPUTS),
        ):
            if value not in allowed:
                raise ValueError(f"{name}={value!r} is not one of {allowed}")
        if self.physics is not None and not isinstance(self.physics, PlantPhysics):
            raise TypeError(f"physics must be a PlantPhysics or None, got "
                            f"{type(self.physics).__name__}")
