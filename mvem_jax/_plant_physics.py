"""Plant physics the model lacks: a load- and speed-dependent fuel-film law and a
per-scenario choice of the manifold's pressure equation.

`PlantPhysics` travels in `ModelOptions.physics` (default `None`: the model's own
equations, unchanged). It is data, so a batch may mix plants (`simulate_closed_loop_batch`
with per-scenario fields, or `vmap`). Users build it through `mvem_jax.Plant`.

**The fuel-film law.** The model's film (docs/engine.md section 3.4) has X = c0 + c1·α and a
constant τ_f. Hendricks' regressions for a 1.1 L four-cylinder engine make both depend
on the manifold pressure p_i [bar] and the speed n [krpm] instead (the form quoted by the
public engine-lab model, `hirth3203/mvem.py`):

    X_H(p, n)   = 0.68 − 0.277·p − 0.055·n
    τ_H(p, n)   = 1.35·(1.68 − 0.672·n)·(p − 0.825)² + (0.15 − 0.06·n) + 0.56   [s]

The map used here keeps those slopes and is *anchored* at the model's operating point
(p0, n0) at a throttle angle α0: X_map = X_H − X_H(p0, n0) + X(α0) and
τ_map = τ_f·τ_H/τ_H(p0, n0), so at the nominal point the map equals the model's film
(`film_map_coefficients` in `mvem_jax._plant`). τ_map scales with the engine's own τ_f,
so a fleet whose τ_f is dispersed keeps its dispersion under the map. With
`film_weight` w the plant's film is X = X_model + w·(X_map − X_model),
τ = τ_f + w·(τ_map − τ_f) (0: the model, 1: the map), X clipped to [0, 0.9] and τ to
[0.05, 1.5] s as in the quoted source.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._params import EngineParams

HENDRICKS_X = (0.68, -0.277, -0.055)
"""X_H = c0 + c_p·p_i[bar] + c_n·n[krpm] (module docstring)."""
HENDRICKS_TAU = (1.35, -0.672, 1.68, 0.825, -0.06, 0.15, 0.56)
"""τ_H = a·(b·n + c)·(p − d)² + (e·n + f) + g [s], (a, b, c, d, e, f, g)."""
X_CLIP = (0.0, 0.9)
TAU_CLIP_S = (0.05, 1.5)
DEFAULT_ANCHOR_DEG = 30.0


class PlantPhysics(eqx.Module):
    """The plant's departures in the vector field (`ModelOptions.physics`).

    **Fields** (scalars per scenario: shape () or, in a batch kernel's block, (b,)):
    - `film_weight` [-] in [0, 1]: 0 the model's film, 1 the map (module docstring).
    - `film_x` (3,) [-, 1/bar, 1/krpm]: X_map = c0 + c_p·p_i + c_n·n.
    - `film_tau` (7,): (a, b, c, d, e, f, g) of the relative time constant
      τ_map/τ_f = a·(b·n + c)·(p_i − d)² + (e·n + f) + g [-] (1 at the anchor; the
      anchoring scale folded into a, e, f, g).
    - `adiabatic`: `None` (the pressure form of `ModelOptions.pressure_form`) or a bool
      array: True where the plant uses the adiabatic pressure equation.
    """

    film_weight: Float[Array, "*b"] | None = None
    film_x: Float[Array, "*b 3"] | None = None
    film_tau: Float[Array, "*b 7"] | None = None
    adiabatic: Array | None = None


def _coef(c, i):
    """Component i of a coefficient field: (k,) -> scalar, (k, b) rows -> (b,)."""
    return c[i]


def film_fraction(params: EngineParams, physics: PlantPhysics | None, throttle_deg, p_i, n):
    """The plant's film fraction X [-] at throttle α [deg], pressure p_i [bar], speed n
    [krpm]: the model's c0 + c1·α without a film map."""
    x_model = params.x_film[0] + params.x_film[1] * throttle_deg
    if physics is None or physics.film_weight is None:
        return x_model
    c = physics.film_x
    x_map = jnp.clip(_coef(c, 0) + _coef(c, 1) * p_i + _coef(c, 2) * n, *X_CLIP)
    return x_model + physics.film_weight * (x_map - x_model)


def film_time(params: EngineParams, physics: PlantPhysics | None, p_i, n):
    """The plant's film time constant τ_f [s] at p_i [bar], n [krpm]: the model's
    constant without a film map."""
    if physics is None or physics.film_weight is None:
        return params.tau_f
    c = physics.film_tau
    rel = (_coef(c, 0) * (_coef(c, 1) * n + _coef(c, 2)) * (p_i - _coef(c, 3)) ** 2
           + (_coef(c, 4) * n + _coef(c, 5)) + _coef(c, 6))
    tau_map = jnp.clip(params.tau_f * rel, *TAU_CLIP_S)
    return params.tau_f + physics.film_weight * (tau_map - params.tau_f)


def hendricks_x(p_i, n):
    """Hendricks' film fraction X_H(p_i [bar], n [krpm]) (unanchored)."""
    c0, cp, cn = HENDRICKS_X
    return c0 + cp * p_i + cn * n


def hendricks_tau(p_i, n):
    """Hendricks' film time constant τ_H(p_i [bar], n [krpm]) [s] (unanchored)."""
    a, b, c, d, e, f, g = HENDRICKS_TAU
    return a * (b * n + c) * (p_i - d) ** 2 + (e * n + f) + g


def pressure_rate(options, physics: PlantPhysics | None, isothermal, adiabatic):
    """dp_i/dt [bar/s] of the plant: `isothermal()` or `adiabatic()` (callables, so
    only the form in use is built) by `options.pressure_form`, or per scenario by
    `physics.adiabatic` (True: adiabatic)."""
    if options.pressure_form == "adiabatic":
        return adiabatic()
    if physics is None or physics.adiabatic is None:
        return isothermal()
    return jnp.where(physics.adiabatic, adiabatic(), isothermal())
