"""Fleets of engines: `EngineParams` whose fields carry a leading scenario axis.

An `EngineParams` is *shared* when every field has its default shape (a scalar, or (3,)
/ (2,) for the coefficient vectors), and a *fleet* when some fields have one more,
leading, axis of the fleet's size n: `V_i` (n,), `eta_lam` (n, 3). Shared and
per-scenario fields mix freely. `simulate_closed_loop_batch` takes either; a single-
scenario function takes one engine and is `vmap`ped over a fleet with
`in_axes=params_axes(fleet)`.

`sample_fleet` draws a seeded fleet around a base engine: each named parameter is
dispersed by a relative standard deviation (normal or uniform draw of the same std),
and a rare draw outside the parameter's physical range (`PHYSICAL_RANGES`) is clipped
to it; a dispersion that would put more than `max_clip` of the draws outside is an error.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import did_you_mean
from ._params import PARAM_NAMES, EngineParams

DISTRIBUTIONS = ("normal", "uniform")

# (lo, hi, lo_open, hi_open) per parameter: one tuple for every component, or a list of
# one tuple per component (coefficient vectors). None: unbounded on that side.
_POS = (0.0, None, True, False)
_NONNEG = (0.0, None, False, False)
_FINITE = (None, None, False, False)
PHYSICAL_RANGES: dict = {
    "p_a": _POS, "T_a": _POS, "R": _POS,
    "kappa": (1.0, 5.0 / 3.0, True, False),  # ideal gas: 1 < κ ≤ 5/3
    "m_at1": _POS, "m_at0": _NONNEG,
    "alpha0_deg": (0.0, 90.0, False, True),
    "p_c": (0.0, 1.0, True, True),  # a pressure ratio
    "V_i": _POS, "V_d": _POS, "n_cyl": _POS,
    "s_i": _POS, "y_i": _FINITE,  # volumetric efficiency rises with p_i
    "m_egr": _NONNEG, "T_egr": _POS,
    "H_u": _POS, "I_ac": _POS, "k_b": _NONNEG,
    "eta_lam": [_FINITE] * 3,
    "eta_n": [(0.0, 1.0, True, False), _FINITE, _FINITE],  # c0: the peak efficiency
    "eta_n_offset": _FINITE,
    "eta_p": [_FINITE] * 3,
    "d_theta_deg": _FINITE, "sigma_mbt_deg": _POS,
    "friction": [_FINITE] * 3, "pumping": [_FINITE] * 2,
    "x_film": [(0.0, 1.0, False, False), _NONNEG],  # X = c0 + c1·α, a fraction
    "tau_f": _POS, "L_th": _POS, "tau_ego": _POS,
    "exhaust_delay": [_POS, _NONNEG],
}
"""Physical range of every `EngineParams` field (per component for the coefficient
vectors) that `sample_fleet` clips to: `(lo, hi, lo_open, hi_open)`, `None` unbounded.
Volumes, inertias, time constants, temperatures, heating value: > 0; leak and EGR flows,
load coefficient: ≥ 0; `kappa` in (1, 5/3]; `p_c` in (0, 1); `alpha0_deg` in [0, 90);
η_n's peak c0 in (0, 1]; the film fraction's c0 in [0, 1] and slope ≥ 0; other
polynomial coefficients, `y_i`, `eta_n_offset`, `d_theta_deg`: finite."""

# An open end of a range is clipped to this fraction of the base's distance inside it.
_OPEN_INSET = 1e-6


def _default_shapes() -> dict[str, tuple[int, ...]]:
    # From the dataclass defaults (Python numbers and tuples): no array at import.
    return {f.name: np.shape(f.default) for f in dataclasses.fields(EngineParams)}


def per_scenario_fields(params: EngineParams, batch: int | None = None) -> tuple[str, ...]:
    """Names of the fields of `params` that carry a leading scenario axis.

    A field is per-scenario when it has one axis more than its default shape. With
    `batch` given, that axis must have that size, else a `ValueError` naming the field
    and the expected shape; any other shape is a `ValueError` too."""
    shapes = _default_shapes()
    names, sizes = [], {}
    for name in PARAM_NAMES:
        shape, base = tuple(jnp.shape(getattr(params, name))), shapes[name]
        if shape == base:
            continue
        if len(shape) == len(base) + 1 and shape[1:] == base:
            names.append(name)
            sizes[name] = shape[0]
            continue
        per = (batch, *base) if batch is not None else f"(n,) + {base}"
        want = f"{base} (shared) or {per}"
        raise ValueError(f"EngineParams.{name} has shape {shape}; expected {want}")
    if batch is not None:
        for name, size in sizes.items():
            if size != batch:
                raise ValueError(f"EngineParams.{name} has shape {jnp.shape(getattr(params, name))}"
                                 f"; expected {shapes[name]} (shared) or "
                                 f"{(batch, *shapes[name])} (per scenario, batch of {batch})")
    elif len(set(sizes.values())) > 1:
        raise ValueError(f"per-scenario EngineParams fields have different leading sizes: "
                         f"{sizes}")
    return tuple(names)


def fleet_size(params: EngineParams) -> int | None:
    """The number of engines in a fleet (the leading size of its per-scenario fields), or
    `None` for a shared (single-engine) `EngineParams`."""
    names = per_scenario_fields(params)
    return int(jnp.shape(getattr(params, names[0]))[0]) if names else None


def params_axes(params: EngineParams) -> EngineParams:
    """`vmap` axes for `params`: a pytree of the structure of `EngineParams` with 0 on the
    per-scenario fields and `None` on the shared ones, e.g.

        jax.vmap(lambda p, a: simulate_closed_loop(p, ctrl, a),
                 in_axes=(params_axes(fleet), 0))(fleet, throttle)
    """
    names = set(per_scenario_fields(params))
    leaves = [0 if name in names else None for name in PARAM_NAMES]
    return jax.tree.unflatten(jax.tree.structure(params), leaves)


def _did_you_mean(name: str) -> str:
    return did_you_mean(name, PARAM_NAMES)


def _check_dispersion(dispersion) -> dict[str, float]:
    if not isinstance(dispersion, Mapping):
        raise TypeError(f"dispersion must be a mapping {{parameter name: relative std}}, got "
                        f"{type(dispersion).__name__}")
    out = {}
    for name, rel in dispersion.items():
        if name not in PARAM_NAMES:
            raise ValueError(f"dispersion: unknown parameter name {name!r}"
                             f"{_did_you_mean(str(name))} (allowed: {', '.join(PARAM_NAMES)})")
        if isinstance(rel, bool) or not isinstance(rel, int | float | np.number):
            raise ValueError(f"dispersion[{name!r}] must be a real number (relative std), got "
                             f"{rel!r}")
        rel = float(rel)
        if not math.isfinite(rel) or rel < 0:
            raise ValueError(f"dispersion[{name!r}] must be finite and >= 0 (a relative std), "
                             f"got {rel}")
        out[name] = rel
    return out


def _cdf(distribution: str, x: float) -> float:
    """P(Z < x) for the unit-variance draw Z."""
    if distribution == "normal":
        return 0.5 * math.erfc(-x / math.sqrt(2.0))
    return min(max((x + math.sqrt(3.0)) / (2.0 * math.sqrt(3.0)), 0.0), 1.0)


def _fmt_range(r) -> str:
    lo, hi, lo_open, hi_open = r
    return (f"{'(' if lo_open or lo is None else '['}{'-inf' if lo is None else lo}, "
            f"{'inf' if hi is None else hi}{')' if hi_open or hi is None else ']'}")


def _clip_bounds(name: str, base: np.ndarray, rel: float, distribution: str,
                 max_clip: float):
    """Per component: (lo, hi) to clip to, after checking the base value and the share of
    draws that fall outside the physical range."""
    ranges = PHYSICAL_RANGES[name]
    ranges = [ranges] * max(base.size, 1) if isinstance(ranges, tuple) else ranges
    los, his = [], []
    for i, (b, r) in enumerate(zip(base.reshape(-1), ranges)):
        lo, hi, lo_open, hi_open = r
        label = name if base.ndim == 0 else f"{name}[{i}]"
        below = lo is not None and (b <= lo if lo_open else b < lo)
        above = hi is not None and (b >= hi if hi_open else b > hi)
        if below or above:
            raise ValueError(f"sample_fleet: base value {label} = {b} is outside its physical "
                             f"range {_fmt_range(r)}: no draw around it is possible")
        s = abs(b * rel)
        p_out = 0.0
        if s > 0:
            p_out += _cdf(distribution, (lo - b) / s) if lo is not None else 0.0
            p_out += _cdf(distribution, (b - hi) / s) if hi is not None else 0.0
        if p_out > max_clip:
            raise ValueError(
                f"sample_fleet: dispersion[{name!r}] = {rel} ({distribution}) puts "
                f"{p_out:.3g} of the draws of {label} (base {b}) outside its physical range "
                f"{_fmt_range(r)}, more than max_clip = {max_clip}: lower the dispersion")
        los.append(-np.inf if lo is None else lo + (_OPEN_INSET * (b - lo) if lo_open else 0.0))
        his.append(np.inf if hi is None else hi - (_OPEN_INSET * (hi - b) if hi_open else 0.0))
    return np.reshape(los, base.shape), np.reshape(his, base.shape)


def sample_fleet(key, n: int, dispersion: Mapping[str, float],
                 base: EngineParams | None = None, *, distribution: str = "normal",
                 max_clip: float = 1e-3) -> EngineParams:
    """A seeded fleet of `n` engines around `base`.

    **Arguments:**
    - `key`: a `jax.random` key.
    - `n`: the fleet size (int ≥ 1).
    - `dispersion`: {parameter name (`PARAM_NAMES`): relative standard deviation ≥ 0}.
      Each engine's value is base·(1 + rel·Z), Z ~ N(0, 1) (`distribution="normal"`) or
      Z ~ U(−√3, √3) (`"uniform"`, the same std), drawn independently per engine, per
      parameter and per component of a coefficient vector. Each parameter's draws come
      from `fold_in(key, its index in PARAM_NAMES)`: adding a parameter to `dispersion`
      leaves the others' draws unchanged. A parameter whose base is 0 cannot be
      dispersed relatively (`ValueError`).
    - `base`: the nominal engine (default `EngineParams()`), shared (no per-scenario
      field) and concrete.
    - `max_clip`: the largest probability of a draw outside the physical range
      (`PHYSICAL_RANGES`, computed from the distribution, so independent of the seed)
      that is accepted; such draws are clipped to the range (an open end: just inside
      it). Above it, a `ValueError` names the parameter.

    **Returns:** an `EngineParams` whose every field has a leading axis of size `n`
    (undispersed fields are `base`'s value broadcast), each in the dtype of `base`'s field.
    `simulate_closed_loop_batch` takes it as it is; `vmap` a single-scenario function over
    it with `in_axes=params_axes(fleet)` (all 0 here).
    """
    base = EngineParams() if base is None else base
    if not isinstance(base, EngineParams):
        raise TypeError(f"base must be an EngineParams, got {type(base).__name__}")
    if per_scenario_fields(base):
        raise ValueError(f"base must be one engine (shared fields), got per-scenario fields "
                         f"{list(per_scenario_fields(base))}")
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be an int >= 1 (the fleet size), got {n!r}")
    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"distribution={distribution!r} is not one of {DISTRIBUTIONS}")
    if not (isinstance(max_clip, int | float) and 0.0 <= max_clip < 1.0):
        raise ValueError(f"max_clip must be a probability in [0, 1), got {max_clip!r}")
    rels = _check_dispersion(dispersion)
    n = int(n)
    values = {}
    for idx, name in enumerate(PARAM_NAMES):
        b = getattr(base, name)
        rel = rels.get(name, 0.0)
        if rel == 0.0:
            values[name] = jnp.broadcast_to(b, (n, *b.shape))
            continue
        b_np = np.asarray(b, dtype=float)
        if np.all(b_np == 0):
            raise ValueError(f"dispersion[{name!r}]: the base value is 0, which a relative "
                             "dispersion leaves at 0; set the base value first")
        lo, hi = _clip_bounds(name, b_np, rel, distribution, max_clip)
        k = jax.random.fold_in(key, idx)
        shape = (n, *b.shape)
        if distribution == "normal":
            z = jax.random.normal(k, shape, dtype=b.dtype)
        else:
            r3 = math.sqrt(3.0)
            z = jax.random.uniform(k, shape, dtype=b.dtype, minval=-r3, maxval=r3)
        v = b * (1.0 + jnp.asarray(rel, b.dtype) * z)
        values[name] = jnp.clip(v, jnp.asarray(lo, b.dtype), jnp.asarray(hi, b.dtype))
    return EngineParams(**values)
