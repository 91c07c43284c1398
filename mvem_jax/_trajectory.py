"""The time-series pytree every rollout returns, and the per-sample record helper."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._state import EngineState


class Trajectory(eqx.Module):
    """A rollout: row k is the measurement at t_k; the input of row k acts on [t_k, t_k+dt).

    **Fields** (N samples; under `vmap` a leading batch axis):
    - `time_s` [s] (N,).
    - `throttle_deg` [deg] (N,), `fuel_kg_s` [kg/s] (N,): the held inputs (the fuel
      *command*; an injector fault changes what is delivered, not this).
    - `y_meas` (N, 4): measured speed [rpm], pressure [bar], temperature [K], AFR, with
      sensor faults and noise.
    - `y_true` (N, 4): the same outputs without sensor faults and noise.
    - `afr_instant` (N,): the instantaneous AFR ṁ_ap/ṁ_f.
    - `active` (N, 6): fault magnitudes in force at each sample (order `FAULT_NAMES`).
    - `label` (N,) int: 0 = no fault, i + 1 = fault `FAULT_NAMES[i]` (the first active).
    - `state` (`EngineState` of (N,) arrays): the full model state at t_k.
    - `controller`: closed loop only: the controller's per-sample terms, else `None`.
    - `ok` () bool: every solve succeeded and every value is finite.
    """

    time_s: Float[Array, " N"]
    throttle_deg: Float[Array, " N"]
    fuel_kg_s: Float[Array, " N"]
    y_meas: Float[Array, "N 4"]
    y_true: Float[Array, "N 4"]
    afr_instant: Float[Array, " N"]
    active: Float[Array, "N 6"]
    label: Int[Array, " N"]
    state: EngineState
    controller: object
    ok: Bool[Array, ""]


def fault_label(active: Float[Array, "6"]) -> Int[Array, ""]:
    """0 when no fault is in force, else 1 + index of the first active fault."""
    on = active != 0
    return jnp.where(jnp.any(on), jnp.argmax(on) + 1, 0)


def all_finite(tree) -> Bool[Array, ""]:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))
