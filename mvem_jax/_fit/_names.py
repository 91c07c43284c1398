"""Fitted parameters by name: `"V_i,x_film[1]"` -> `Slot`s, and reading/writing the
scalars they name in an `EngineParams` (part of `fit_parameters`, `_fit.py`)."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._params import PARAM_NAMES, EngineParams, replace_params

_NAME = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*(\d+)\s*\])?\s*$")

# --------------------------------------------------------------------------- names


class Slot(eqx.Module):
    """One fitted scalar: field `name` of `EngineParams`, element `index` (None: scalar)."""

    name: str = eqx.field(static=True)
    index: int | None = eqx.field(static=True)

    @property
    def label(self) -> str:
        return self.name if self.index is None else f"{self.name}[{self.index}]"


def parse_names(names: str | Sequence[str], params: EngineParams | None = None
                ) -> tuple[Slot, ...]:
    """`"V_i,x_film[1]"` or `["V_i", "x_film"]` -> one `Slot` per fitted scalar.

    A vector field without an index (`"x_film"`) means all its elements."""
    params = EngineParams() if params is None else params
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    names = list(names)
    if not names:
        raise ValueError("names: give at least one parameter to fit; allowed names: "
                         + ", ".join(PARAM_NAMES))
    slots: list[Slot] = []
    for raw in names:
        m = _NAME.match(str(raw))
        if m is None or m[1] not in PARAM_NAMES:
            raise ValueError(f"names: unknown parameter {raw!r}; allowed names: "
                             f"{', '.join(PARAM_NAMES)} (vector fields also as NAME[i])")
        field, index = m[1], (None if m[2] is None else int(m[2]))
        size = int(np.size(getattr(params, field)))
        is_vector = np.ndim(getattr(params, field)) > 0
        if index is not None and not is_vector:
            raise ValueError(f"names: {field!r} is a scalar and takes no index, got {raw!r}")
        if index is not None and index >= size:
            raise ValueError(f"names: {raw!r}: index out of range, {field} has {size} "
                             f"elements (0..{size - 1})")
        new = ([Slot(field, i) for i in range(size)] if is_vector and index is None
               else [Slot(field, index)])
        for s in new:
            if s in slots:
                raise ValueError(f"names: {s.label!r} is named twice")
            slots.append(s)
    return tuple(slots)


def _get(params: EngineParams, slot: Slot) -> float:
    v = np.asarray(getattr(params, slot.name))
    return float(v if slot.index is None else v[slot.index])


def _values_for(slots, spec, what: str, params: EngineParams, strict: bool = True
                ) -> np.ndarray:
    """Per-slot values from `spec`: None (take `params`), an `EngineParams`, or a mapping
    keyed by field name (whole field) or label (`x_film[1]`); with `strict`, a key that
    is not fitted is an error, else ignored."""
    out = np.array([float(_get(params, s)) for s in slots])
    if spec is None:
        return out
    if isinstance(spec, EngineParams):
        return np.array([float(_get(spec, s)) for s in slots])
    if not isinstance(spec, Mapping):
        raise ValueError(f"{what} must be None, an EngineParams or a dict name -> value")
    labels = [s.label for s in slots]
    fields = {s.name for s in slots}
    for key, value in spec.items():
        if key in labels:
            out[labels.index(key)] = float(value)
        elif key in fields:
            vals = np.atleast_1d(np.asarray(value, float))
            idx = [i for i, s in enumerate(slots) if s.name == key]
            if vals.size == 1:
                vals = np.full(len(idx), float(vals[0]))
            if vals.size != len(idx):
                raise ValueError(f"{what}[{key!r}]: expected {len(idx)} value(s), "
                                 f"got {vals.tolist()}")
            for i, v in zip(idx, vals):
                out[i] = float(v)
        elif strict:
            raise ValueError(f"{what}: {key!r} is not among the fitted parameters {labels}")
    return out


def _with_values(params: EngineParams, slots, values) -> EngineParams:
    """`params` with the fitted slots set to `values` (traceable)."""
    fields: dict[str, Any] = {}
    concrete = isinstance(values, np.ndarray)  # NumPy in, no tiny eager JAX dispatches
    for slot, v in zip(slots, values):
        if slot.index is None:
            fields[slot.name] = v
        else:
            base = fields.get(slot.name, getattr(params, slot.name))
            if concrete:
                base = np.array(base, dtype=float)
                base[slot.index] = v
                fields[slot.name] = base
            else:
                fields[slot.name] = jnp.asarray(base).at[slot.index].set(v)
    return replace_params(params, **fields)
