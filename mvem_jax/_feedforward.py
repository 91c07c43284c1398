"""The feed-forward controller: a throttle → fuel look-up table (paper section 3.1).

The paper tuned, for each throttle angle 20, 25, …, 60°, the gain k of its eq. 7
(ṁ_fi = k·α) until the model's AFR was 14.7. `calibrate_feedforward` does the same on
our model by solving for the steady state at a target AFR.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_range
from ._params import EngineParams
from ._state import ModelOptions
from ._steady import steady_state

TABLE_ANGLES_DEG = tuple(float(a) for a in range(20, 65, 5))
PAPER_TABLE2_FUEL = (
    0.0006288, 0.0013630, 0.0020469, 0.0025487, 0.0028948,
    0.0031198, 0.0032540, 0.0033456, 0.0034092,
)
"""The paper's Table 2: injected fuel [kg/s] for AFR 14.7 at 20, 25, …, 60°."""
PAPER_TABLE2_GAIN = (
    0.00003144, 0.00005452, 0.00006823, 0.00007282, 0.00007237,
    0.00006933, 0.00006508, 0.00006083, 0.00005682,
)


class FeedForwardTable(eqx.Module):
    """A throttle → fuel table, linearly interpolated in α and clamped outside it.

    **Fields:**
    - `angles_deg` [deg] (M,): increasing throttle angles.
    - `fuel_kg_s` [kg/s] (M,): the fuel command at each angle.
    """

    angles_deg: Float[Array, " M"] = eqx.field(converter=jnp.asarray)
    fuel_kg_s: Float[Array, " M"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        a = self.angles_deg
        if jnp.ndim(a) != 1 or jnp.shape(a) != jnp.shape(self.fuel_kg_s) or a.shape[0] < 2:
            raise ValueError("FeedForwardTable: angles_deg and fuel_kg_s must be 1-D, of equal "
                             f"length >= 2; got {jnp.shape(a)} and {jnp.shape(self.fuel_kg_s)}")
        if not isinstance(a, jax.core.Tracer) and not np.all(np.diff(np.asarray(a)) > 0):
            raise ValueError("FeedForwardTable: angles_deg must be strictly increasing")

    @property
    def gain(self) -> Float[Array, " M"]:
        """The gain k of the paper's eq. 7, ṁ_fi = k·α [kg/s per deg]."""
        return self.fuel_kg_s / self.angles_deg

    def __call__(self, throttle_deg):
        """Feed-forward fuel [kg/s] at `throttle_deg` (clamped to the table's ends)."""
        return jnp.interp(throttle_deg, self.angles_deg, self.fuel_kg_s)


def paper_table(dtype=None) -> FeedForwardTable:
    """The paper's own Table 2 as a feed-forward table."""
    return FeedForwardTable(jnp.asarray(TABLE_ANGLES_DEG, dtype),
                            jnp.asarray(PAPER_TABLE2_FUEL, dtype))


def calibrate_feedforward(
    params: EngineParams | None = None,
    angles_deg=TABLE_ANGLES_DEG,
    afr: float = 14.7,
    options: ModelOptions = ModelOptions(),
) -> FeedForwardTable:
    """Calibrate the table on the model: steady-state fuel for `afr` at each angle.

    Differentiable in `params` (implicit function theorem through the root finder).
    """
    params = EngineParams() if params is None else params
    angles = jnp.asarray(check_range(angles_deg, "angles_deg", 15.0, 90.0, unit="deg"),
                         jnp.result_type(params.p_a))
    check_range(afr, "afr", 0.0, None, lo_open=True)
    fuel = jax.vmap(lambda a: steady_state(params, a, afr=afr, options=options).fuel_kg_s)(
        angles)
    return FeedForwardTable(angles, fuel)
