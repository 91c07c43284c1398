"""Outputs and sensors: true outputs, sensor faults, optional seeded noise.

Output order everywhere: speed [rpm], manifold pressure [bar], manifold
temperature [K], AFR [-].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._faults import sensor_factors
from ._params import EngineParams
from ._state import EngineState, Inputs, ModelOptions
from ._vector_field import flows

OUTPUT_NAMES: tuple[str, ...] = ("speed", "pressure", "temperature", "afr")
OUTPUT_UNITS: tuple[str, ...] = ("rpm", "bar", "K", "-")


def true_outputs(params: EngineParams, y: EngineState, inputs: Inputs, active,
                 options: ModelOptions) -> Float[Array, "4"]:
    """The fault-free, noise-free outputs (what a perfect sensor would read).

    The AFR is the EGO-sensor value L_th·λ_s by default (`options.afr_output="ego"`),
    or the instantaneous ṁ_ap/ṁ_f (`"instant"`)."""
    if options.afr_output == "ego":
        afr = params.L_th * y.lam_s
    else:
        afr = flows(params, y, inputs, active, options).afr
    return jnp.stack([1000.0 * y.n, y.p_i, y.T_i, afr])


def measure(y_true: Float[Array, "4"], active: Float[Array, "6"], noise=0.0,
            key=None, *, offset=None, stuck=None) -> Float[Array, "4"]:
    """Measured outputs: true × (1 + sensor fault) × (1 + noise·ε) + offset, ε ~ N(0, 1);
    a stuck sensor reads its offset alone.

    **Arguments:**
    - `y_true`: (4,) true outputs.
    - `active`: (6,) fault magnitudes in force.
    - `noise`: relative standard deviation of the sensor noise, scalar or (4,); 0 = off.
    - `key`: a `jax.random` key; needed only when the noise is non-zero.
    - `offset`: (4,) additive sensor offsets in force [output units], or `None` (none);
      `stuck`: (4,) bool, the sensors stuck at their `offset`, or `None`
      (`FaultSet.sensor_offsets`). Zero offsets and no stuck sensor give the readings
      without them bit for bit.
    """
    y = y_true * sensor_factors(active)
    if key is not None:
        eps = jax.random.normal(key, y.shape, dtype=y.dtype)
        y = y * (1.0 + jnp.asarray(noise, y.dtype) * eps)
    if offset is not None:
        off = jnp.asarray(offset, y.dtype)
        y = y + off if stuck is None else jnp.where(stuck, off, y + off)
    return y
